"""The learner process: a thin shell around `learner.core.Learner`.

It owns the transport (subscriptions, publishers, the latest-weights queryable, liveliness and
heartbeats), the run folder (progress.csv, TensorBoard, checkpoints) and the loop:

    ingest every chunk that arrived -> update if the rate limiter allows, else wait for data
    -> broadcast weights every `weights_every` updates -> progress every 0.5 s -> checkpoint timer

It stops when the budget is spent (after announcing `done` for a grace period, so that actors
and evaluators see it) or when `stop` is set (SIGINT/SIGTERM), writing a final checkpoint.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from learner.core import LEARNER_ID, Learner
from mvd.config import RunConfig, save_config, train_cameras
from mvd.envs import obs_spec_of
from mvd.golden import code_version
from mvd.process import torch_threads
from mvd.runlog import (
    EPISODE_COLUMNS,
    LEARNER_LOCK,
    PROGRESS_COLUMNS,
    CsvLog,
    Scalars,
    run_dir,
    try_lock,
)
from protocol import encode, keys
from protocol.codec import Limits
from protocol.heartbeat import Heartbeats
from protocol.messages import EvalResult, Progress, RunInfo, TransitionChunk
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Transport

log = logging.getLogger("mvd.learner")

PROGRESS_EVERY_S = 0.5
ROW_EVERY_S = 2.5
"""progress.csv gets a row this often, and with every update's logged stats."""
DONE_GRACE_S = 2.0
FINAL_CHECKPOINT_RETRY_S = 60.0
RATE_WINDOW_S = 30.0
RECENT_EPISODES = 10


@dataclass
class _Open:
    episode_id: int
    steps: int = 0
    ret: float = 0.0


@dataclass
class TrainingEpisodes:
    """Training-episode return and success per actor, from the chunks the learner ingests (an
    episode is seen whole only when every one of its chunks arrived: a gap, or an actor's
    restart, drops the open one). `add` returns the `EPISODE_COLUMNS` row of an episode that
    ended; `columns` are progress.csv's episode columns."""

    recent: deque[tuple[float, bool]] = field(default_factory=lambda: deque(maxlen=RECENT_EPISODES))
    ended: int = 0
    _open: dict[str, _Open] = field(default_factory=dict)
    _next_step: dict[str, int] = field(default_factory=dict)

    def add(self, chunk: TransitionChunk, env_steps: int) -> dict[str, float | int | str] | None:
        sender = chunk.sender
        ep = self._open.get(sender)
        if chunk.first_step == 0 or ep is None or ep.episode_id != chunk.episode_id:
            ep = _Open(chunk.episode_id) if chunk.first_step == 0 else None
        elif self._next_step.get(sender) != chunk.first_step:
            ep = None  # a lost chunk: this episode's return is unknown
        if ep is None:
            self._open.pop(sender, None)
            return None
        ep.steps += len(chunk.rewards)
        ep.ret += float(chunk.rewards.sum())
        self._open[sender] = ep
        self._next_step[sender] = chunk.first_step + len(chunk.rewards)
        if not (bool(chunk.terminated[-1]) or bool(chunk.truncated[-1])):
            return None
        del self._open[sender]
        success = bool(chunk.success[-1])
        self.recent.append((ep.ret, success))
        self.ended += 1
        return {"time": time.time(), "env_steps": env_steps, "actor": sender,
                "episode_id": ep.episode_id, "steps": ep.steps, "return": ep.ret,
                "success": int(success), "policy_version": chunk.policy_version}  # fmt: skip

    def columns(self) -> dict[str, float | int]:
        n = len(self.recent)
        return {
            "episodes": self.ended,
            "episode_return": sum(r for r, _ in self.recent) / n if n else math.nan,
            "episode_success": sum(s for _, s in self.recent) / n if n else math.nan,
        }


class WindowRate:
    """Env steps per second over the last `window_s` seconds (monotonic clock)."""

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self.points: deque[tuple[float, int]] = deque()

    def add(self, t: float, steps: int) -> float:
        self.points.append((t, steps))
        while len(self.points) > 2 and t - self.points[1][0] >= self.window_s:
            self.points.popleft()
        (t0, s0), (t1, s1) = self.points[0], self.points[-1]
        return (s1 - s0) / (t1 - t0) if t1 - t0 > 0 else math.nan


def run_learner(
    cfg: RunConfig,
    transport: Transport,
    stop: threading.Event,
    *,
    resume: bool = True,
    fresh: bool = False,
) -> Learner:
    """The learner process's loop. `fresh`: start over when the run has checkpoints but none
    reads (else `NoReadableCheckpointError`)."""
    path = run_dir(cfg.runs_dir, cfg.run_id)
    lock = try_lock(path / LEARNER_LOCK)  # says "live" to status/evaluate (deploy/runs.py)
    if lock is None:
        log.warning("another live learner holds %s", path / LEARNER_LOCK)
    try:
        return _run_learner(cfg, transport, stop, path, resume=resume, fresh=fresh)
    finally:
        if lock is not None:
            lock.close()


def _run_learner(
    cfg: RunConfig,
    transport: Transport,
    stop: threading.Event,
    path: Path,
    *,
    resume: bool,
    fresh: bool,
) -> Learner:
    save_config(cfg, path / "config.json")
    torch_threads(cfg.agent.threads)
    learner = Learner(cfg, obs_spec_of(cfg.env))  # no simulator needed
    if resume:
        t0 = time.monotonic()
        ckpt = learner.resume(path / "checkpoints", log=log.warning, fresh=fresh)
        if ckpt:
            log.info(
                "resumed from %s at %d updates, replay %d transitions (%.1f s)",
                ckpt, learner.counters.updates, len(learner.replay), time.monotonic() - t0,
            )  # fmt: skip
    progress_log = CsvLog(path / "progress.csv", PROGRESS_COLUMNS)
    episode_log = CsvLog(path / "episodes.csv", EPISODE_COLUMNS)
    episodes = TrainingEpisodes()
    rate = WindowRate()
    scalars = Scalars(path / "tb")

    def write_errors() -> dict[str, int]:
        """Failed writes so far (disk full...), for the supervisor's console (heartbeats)."""
        n = {"csv_write_errors": progress_log.write_errors + episode_log.write_errors,
             "tensorboard_write_errors": scalars.write_errors,
             "checkpoint_write_errors": learner.checkpoint_write_errors}  # fmt: skip
        return {k: v for k, v in n.items() if v}

    def row(p: Progress) -> dict[str, float | int]:
        return {
            **learner.progress_row(p),
            "ingest_steps_per_s_window": rate.add(time.monotonic(), p.env_steps),
            **episodes.columns(),
        }

    run = cfg.run_id
    limits = Limits(cameras=frozenset(train_cameras(cfg)))
    counters = ReceiveCounters()
    eval_counters = ReceiveCounters()
    chunks_sub = transport.subscribe(keys.transitions_all_key(run), maxsize=4096)
    eval_sub = transport.subscribe(keys.eval_all_key(run), maxsize=256)
    beats = Heartbeats(transport, run, "learner", LEARNER_ID)  # the liveliness token, at once

    latest = {"payload": encode(learner.weights_message())}
    transport.serve_latest(keys.latest_weights_key(run), lambda: latest["payload"])
    # Joining commands on hosts without the run folder take the config from here.
    info = encode(RunInfo(run_id=run, sender=LEARNER_ID, seq=0, code_version=code_version(),
                          config=json.dumps(cfg.to_dict())))  # fmt: skip
    transport.serve_latest(keys.config_key(run), lambda: info)

    def publish_weights() -> None:
        latest["payload"] = encode(learner.weights_message())
        transport.publish(keys.weights_key(run), latest["payload"])

    transport.publish(keys.weights_key(run), latest["payload"])
    last_progress = last_row = 0.0
    last_ckpt = time.monotonic()
    done_since: float | None = None

    def checkpoint() -> bool:
        t0 = time.monotonic()
        saved = learner.save_checkpoint(path / "checkpoints")
        log.info("checkpoint %s (%.1f s)", saved, time.monotonic() - t0)
        return saved is not None

    def final_checkpoint() -> None:
        """The last checkpoint holds everything since the one before: on a write error (disk
        full) it is tried again every 5 s for FINAL_CHECKPOINT_RETRY_S when the run ended on
        its own; once only when stopped by a signal (the supervisor's SIGKILL would come next)."""
        deadline = time.monotonic() + FINAL_CHECKPOINT_RETRY_S
        while not checkpoint() and not stop.is_set() and time.monotonic() < deadline:
            log.warning("the final checkpoint failed; trying again in 5 s")
            time.sleep(5.0)

    try:
        while not stop.is_set():
            for msg in receive(chunks_sub, limits, run, counters):
                if isinstance(msg, TransitionChunk) and learner.ingest(msg):
                    ended = episodes.add(msg, learner.counters.env_steps)
                    if ended is not None:
                        episode_log.append(ended)
                        scalars.add(
                            {"charts/episodic_return": float(ended["return"]),
                             "charts/episodic_success": float(ended["success"]),
                             f"charts/{msg.sender}/episodic_return": float(ended["return"]),
                             f"charts/{msg.sender}/episodic_success": float(ended["success"])},
                            learner.counters.env_steps,
                        )  # fmt: skip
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
                if stats or now - last_row >= ROW_EVERY_S:
                    progress_log.append(row(p))
                    last_row = now
                last_progress = now
            beats.beat("done" if learner.done else "running",
                       {"updates": learner.counters.updates,
                        "env_steps": learner.counters.env_steps, **write_errors()})  # fmt: skip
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
        progress_log.append(row(final))
        final_checkpoint()
        scalars.close()
        beats.close()
    return learner
