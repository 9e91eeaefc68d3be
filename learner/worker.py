"""The learner process: a thin shell around `learner.core.Learner`.

It owns the transport (subscriptions, publishers, the latest-weights queryable, liveliness and
heartbeats), the run folder (progress.csv, TensorBoard, checkpoints) and the loop:

    ingest every chunk that arrived -> update if the rate limiter allows, else wait for data
    -> broadcast weights every `weights_every` updates -> progress every 0.5 s -> checkpoint timer

It stops when the budget is spent (after announcing `done` for a grace period, so that actors
and evaluators see it) or when `stop` is set (SIGINT/SIGTERM), writing a final checkpoint.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import torch

from learner.core import LEARNER_ID, Learner
from mvd.config import RunConfig, save_config, train_cameras
from mvd.envs import make_from_config, obs_spec
from mvd.runlog import PROGRESS_COLUMNS, CsvLog, Scalars, run_dir
from mvd.types import ObsSpec
from protocol import encode, keys
from protocol.codec import Limits
from protocol.messages import EvalResult, Heartbeat, TransitionChunk
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Transport

log = logging.getLogger("mvd.learner")

PROGRESS_EVERY_S = 0.5
HEARTBEAT_EVERY_S = 1.0
DONE_GRACE_S = 2.0


def learner_spec(cfg: RunConfig) -> ObsSpec:
    """The observation spec, read off one env instance (closed right away)."""
    env = make_from_config(cfg.env, seed=cfg.seed, task_seed=cfg.seed)
    try:
        return obs_spec(env)
    finally:
        env.close()


def run_learner(
    cfg: RunConfig, transport: Transport, stop: threading.Event, *, resume: bool = True
) -> Learner:
    path = run_dir(cfg.runs_dir, cfg.run_id)
    save_config(cfg, path / "config.json")
    if cfg.agent.threads:
        torch.set_num_threads(cfg.agent.threads)
    learner = Learner(cfg, learner_spec(cfg))
    if resume:
        t0 = time.monotonic()
        ckpt = learner.resume(path / "checkpoints", log=log.warning)
        if ckpt:
            log.info(
                "resumed from %s at %d updates, replay %d transitions (%.1f s)",
                ckpt, learner.counters.updates, len(learner.replay), time.monotonic() - t0,
            )  # fmt: skip
    progress_log = CsvLog(path / "progress.csv", PROGRESS_COLUMNS)
    scalars = Scalars(path / "tb")
    run = cfg.run_id
    limits = Limits(cameras=frozenset(train_cameras(cfg)))
    counters = ReceiveCounters()
    eval_counters = ReceiveCounters()
    chunks_sub = transport.subscribe(keys.transitions_all_key(run), maxsize=4096)
    eval_sub = transport.subscribe(keys.eval_all_key(run), maxsize=256)
    token = transport.declare_token(keys.alive_key(run, "learner", LEARNER_ID))

    latest = {"payload": encode(learner.weights_message())}
    transport.serve_latest(keys.latest_weights_key(run), lambda: latest["payload"])

    def publish_weights() -> None:
        latest["payload"] = encode(learner.weights_message())
        transport.publish(keys.weights_key(run), latest["payload"])

    transport.publish(keys.weights_key(run), latest["payload"])
    last_progress = last_heartbeat = 0.0
    last_ckpt = time.monotonic()
    hb_seq = 0
    done_since: float | None = None

    def checkpoint() -> None:
        t0 = time.monotonic()
        saved = learner.save_checkpoint(path / "checkpoints")
        log.info("checkpoint %s (%.1f s)", saved, time.monotonic() - t0)

    try:
        while not stop.is_set():
            for msg in receive(chunks_sub, limits, run, counters):
                if isinstance(msg, TransitionChunk):
                    learner.ingest(msg)
            for msg in receive(eval_sub, limits, run, eval_counters):
                if isinstance(msg, EvalResult):
                    scalars.add(
                        {f"eval/{msg.camera_set}/success": msg.success_rate,
                         f"eval/{msg.camera_set}/return": msg.mean_return},
                        msg.env_step,
                    )  # fmt: skip
            stats = learner.maybe_update()
            if stats is None:
                time.sleep(0.005)  # the rate limiter says wait for data
                if not learner.done:
                    learner.limiter.note_wait(0.005)
            else:
                if learner.weights_due():
                    publish_weights()
                if stats:
                    scalars.add(stats, learner.counters.updates, prefix="train/")
            now = time.monotonic()
            if now - last_progress >= PROGRESS_EVERY_S or stats:
                p = learner.progress_message(dict(counters.dropped))
                transport.publish(keys.progress_key(run), encode(p))
                if stats or now - last_progress >= 5 * PROGRESS_EVERY_S:
                    progress_log.append(learner.progress_row(p))
                last_progress = now
            if now - last_heartbeat >= HEARTBEAT_EVERY_S:
                hb_seq += 1
                hb = Heartbeat(
                    run_id=run, sender=LEARNER_ID, seq=hb_seq, role="learner",
                    process_id=LEARNER_ID, pid=os.getpid(),
                    status="done" if learner.done else "running",
                    counters={"updates": learner.counters.updates,
                              "env_steps": learner.counters.env_steps},
                )  # fmt: skip
                transport.publish(keys.heartbeat_key(run, "learner", LEARNER_ID), encode(hb))
                last_heartbeat = now
            if now - last_ckpt >= cfg.learner.checkpoint_every_s:
                checkpoint()
                last_ckpt = now
            if learner.done:
                if done_since is None:
                    publish_weights()
                    done_since = now
                    log.info("budget reached: %d env steps", learner.counters.env_steps)
                elif now - done_since >= DONE_GRACE_S:
                    break
    finally:
        final = learner.progress_message(dict(counters.dropped), done=learner.done)
        transport.publish(keys.progress_key(run), encode(final))
        progress_log.append(learner.progress_row(final))
        checkpoint()
        scalars.close()
        token.close()
    return learner
