"""The learner process: a thin shell around `learner.core.Learner`.

The design in full: docs/design/learner.worker.md.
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
from mvd.runlog import (
    EPISODE_COLUMNS,
    LEARNER_LOCK,
    PROGRESS_COLUMNS,
    RATE_MIN_STEPS,
    CsvLog,
    Scalars,
    WandbScalars,
    WindowRate,
    run_dir,
)
from protocol import encode, keys
from protocol.codec import Limits
from protocol.heartbeat import Heartbeats
from protocol.messages import EvalResult, Progress, RunInfo, TransitionChunk
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Transport
from runtime.locks import try_lock
from runtime.process import torch_threads

log = logging.getLogger("mvd.learner")

PROGRESS_EVERY_S = 0.5
ROW_EVERY_S = 2.5
"""progress.csv gets a row this often, and with every update's logged stats."""
DONE_WAIT_S = 900.0
"""The longest the learner stays up after its budget for the actors and evaluators to go: an
evaluator's final evaluation (Panda MVD evaluations took 150-600 s in the CPU study, beside
other work); the supervisor gives them FINAL_EVAL_TIMEOUT_S more once the learner is gone."""
DONE_LINGER_S = 0.5
"""After the last of them has gone (or at once, when none is there): what they sent last is
still read (an evaluator's final result goes out before its token, on another priority)."""
WAITED_FOR = ("actor", "evaluator")
FINAL_CHECKPOINT_RETRY_S = 60.0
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
        return {
            "time": time.time(),
            "env_steps": env_steps,
            "actor": sender,
            "episode_id": ep.episode_id,
            "steps": ep.steps,
            "return": ep.ret,
            "success": int(success),
            "policy_version": chunk.policy_version,
        }

    def columns(self) -> dict[str, float | int]:
        n = len(self.recent)
        return {
            "episodes": self.ended,
            "episode_return": sum(r for r, _ in self.recent) / n if n else math.nan,
            "episode_success": sum(s for _, s in self.recent) / n if n else math.nan,
        }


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
    torch_threads(cfg.agent.threads)
    loop = LearnerLoop(cfg, transport, resume=resume, fresh=fresh)
    try:
        while not stop.is_set() and not loop.finished:
            loop.tick()
    finally:
        loop.close(stop)
    return loop.learner


def wandb_mirror(cfg: RunConfig, path: Path) -> WandbScalars | None:
    """The W&B logger of `logging.wandb` (None when off, or when it cannot start: said once)."""
    if not cfg.logging.wandb:
        return None
    try:
        return WandbScalars(
            cfg.run_id,
            path,
            project=cfg.logging.wandb_project,
            mode=cfg.logging.wandb_mode,
            config=cfg.to_dict(),
        )
    except ImportError:
        log.warning("logging.wandb is on but wandb is not installed: pip install '.[tracking]'")
    except Exception as e:  # no login, no network in online mode: train without it
        log.warning("Weights & Biases did not start (%s): TensorBoard only", e)
    return None


class LearnerLoop:
    """The learner's loop body over a transport (module doc): `tick()` is one iteration; the
    process (`run_learner`) and serial mode (`deploy.serial`) drive the same ticks.

    `progress_every_s` and `idle_s` are the process's pacing: serial mode passes 0 for both
    (progress after every tick, so that actors see the learner's step at once, and no sleep
    while waiting for data), which makes a serial run deterministic for a seed.
    `updates_per_tick`: the process does one update per tick, then reads the wire again;
    serial mode (None) every update the rate limiter allows. `done_wait_s`: after the budget
    is spent, ticks go on, announcing `done`, until no actor or evaluator is left (then
    `DONE_LINGER_S` more) or this long, before `finished` (serial mode: 0, its roles are in
    its own loop)."""

    def __init__(
        self,
        cfg: RunConfig,
        transport: Transport,
        *,
        resume: bool = True,
        fresh: bool = False,
        progress_every_s: float = PROGRESS_EVERY_S,
        idle_s: float = 0.005,
        updates_per_tick: int | None = 1,
        done_wait_s: float = DONE_WAIT_S,
    ) -> None:
        self.cfg, self.transport = cfg, transport
        self.progress_every_s, self.idle_s = progress_every_s, idle_s
        self.updates_per_tick, self.done_wait_s = updates_per_tick, done_wait_s
        self.path = path = run_dir(cfg.runs_dir, cfg.run_id)
        self.lock = try_lock(path / LEARNER_LOCK)  # says "live" to status/evaluate (deploy/runs.py)
        if self.lock is None:
            log.warning("another live learner holds %s", path / LEARNER_LOCK)
        try:
            save_config(cfg, path / "config.json")
            self.learner = learner = Learner(cfg, obs_spec_of(cfg.env))  # no simulator needed
            log.info(
                "precision %s (agent.precision=%s on %s)",
                learner.agent.precision,
                cfg.agent.precision,
                cfg.agent.device,
            )
            if resume:
                t0 = time.monotonic()
                ckpt = learner.resume(path / "checkpoints", log=log.warning, fresh=fresh)
                if ckpt:
                    log.info(
                        "resumed from %s: %d updates, %d transitions in the replay (%.1f s)",
                        ckpt,
                        learner.counters.updates,
                        len(learner.replay),
                        time.monotonic() - t0,
                    )
        except BaseException:  # no checkpoint reads (NoReadableCheckpointError), ...: not live
            if self.lock is not None:
                self.lock.close()
            raise
        self.progress_log = CsvLog(path / "progress.csv", PROGRESS_COLUMNS)
        self.episode_log = CsvLog(path / "episodes.csv", EPISODE_COLUMNS)
        self.episodes = TrainingEpisodes()
        self.rate = WindowRate(min_count=RATE_MIN_STEPS)
        self.scalars = Scalars(path / "tb", mirror=wandb_mirror(cfg, path))
        self.run = run = cfg.run_id
        self.limits = Limits(cameras=frozenset(train_cameras(cfg)))
        self.counters = ReceiveCounters()
        self.eval_counters = ReceiveCounters()
        self.chunks_sub = transport.subscribe(keys.transitions_all_key(run), maxsize=4096)
        self.eval_sub = transport.subscribe(keys.eval_all_key(run), maxsize=256)
        # The liveliness token, and heartbeats from a thread: an update on a slow CPU outlasts
        # the supervisor's silence limit (STALE_AFTER_S).
        self.beats = Heartbeats(transport, run, "learner", LEARNER_ID, background=True)
        self.latest = encode(learner.weights_message())
        transport.serve_latest(keys.latest_weights_key(run), lambda: self.latest)
        # Joining commands on hosts without the run folder take the config from here.
        info = encode(
            RunInfo(
                run_id=run,
                sender=LEARNER_ID,
                seq=0,
                code_version=code_version(),
                config=json.dumps(cfg.to_dict()),
            )
        )
        transport.serve_latest(keys.config_key(run), lambda: info)
        transport.publish(keys.weights_key(run), self.latest)
        self.last_progress = self.last_row = 0.0
        self.last_ckpt = time.monotonic()
        self.done_since: float | None = None
        self.waited_for: set[str] = set()
        """The alive key of every actor and evaluator of the run (their liveliness tokens)."""
        self.alone_since: float | None = None
        transport.watch_liveliness(keys.alive_all_key(run), self._on_alive)

    @property
    def finished(self) -> bool:
        """The budget is spent, `done` announced, and no actor or evaluator is left (for
        `DONE_LINGER_S`), or `done_wait_s` has passed."""
        if self.done_since is None:
            return False
        now = time.monotonic()
        if now - self.done_since >= self.done_wait_s:
            return True
        return self.alone_since is not None and now - self.alone_since >= DONE_LINGER_S

    def _on_alive(self, key: str, alive: bool) -> None:
        """Liveliness callback (a transport thread): track the actors and evaluators."""
        try:
            _, role, _ = keys.parse_alive_key(key)
        except ValueError:
            return
        if role in WAITED_FOR:
            (self.waited_for.add if alive else self.waited_for.discard)(key)

    def tick(self) -> bool:
        """One iteration: ingest what arrived, update (or wait for data), broadcast, progress,
        heartbeat, checkpoint timer. True if it updated."""
        learner, run = self.learner, self.run
        self._receive()
        updated = logged = False
        n = 0
        while self.updates_per_tick is None or n < self.updates_per_tick:
            stats = learner.maybe_update()
            if stats is None:
                break
            n += 1
            updated = True
            if learner.weights_due():
                self._publish_weights()
            if stats:
                logged = True
                self.scalars.add(stats, learner.counters.updates, prefix="train/")
        if not updated and self.idle_s:
            time.sleep(self.idle_s)  # the rate limiter says wait for data
            if not learner.done:
                learner.limiter.note_wait(self.idle_s)
        now = time.monotonic()
        if now - self.last_progress >= self.progress_every_s or logged:
            p = learner.progress_message(dict(self.counters.dropped))
            self.transport.publish(keys.progress_key(run), encode(p))
            if logged or now - self.last_row >= ROW_EVERY_S:
                self.progress_log.append(self._row(p))
                self.last_row = now
            self.last_progress = now
        self.beats.beat(
            "done" if learner.done else "running",
            {
                "updates": learner.counters.updates,
                "env_steps": learner.counters.env_steps,
                **self._write_errors(),
            },
        )
        if now - self.last_ckpt >= self.cfg.learner.checkpoint_every_s:
            self._checkpoint()
            self.last_ckpt = now
        if learner.done and self.done_since is None:
            self._publish_weights()
            self.done_since = now
            log.info("budget reached: %d env steps", learner.counters.env_steps)
        if learner.done:  # `finished` once every actor and evaluator has gone
            self.alone_since = None if self.waited_for else (self.alone_since or now)
        return updated

    def close(self, stop: threading.Event | None = None) -> None:
        """The final progress (with `done` if the budget is spent), row and checkpoint."""
        try:
            learner = self.learner
            final = learner.progress_message(dict(self.counters.dropped), done=learner.done)
            self.transport.publish(keys.progress_key(self.run), encode(final))
            self.progress_log.append(self._row(final))
            self._final_checkpoint(stop or threading.Event())
        finally:
            self.scalars.close()
            self.beats.close()
            if self.lock is not None:
                self.lock.close()

    # -- the parts ---------------------------------------------------------------------------------
    def _receive(self) -> None:
        learner, run = self.learner, self.run
        chunks = receive(self.chunks_sub, self.limits, run, self.counters, expect=TransitionChunk)
        for msg in chunks:
            past = learner.counters.past_budget_steps
            stored = learner.ingest(msg)
            if learner.counters.past_budget_steps > past:
                log.info(
                    "%d env steps of %s past the budget of %d left out",
                    learner.counters.past_budget_steps - past,
                    msg.sender,
                    self.cfg.total_steps,
                )
            if stored is not None:  # as it went into the replay: cut at the budget
                ended = self.episodes.add(stored, learner.counters.env_steps)
                if ended is not None:
                    self.episode_log.append(ended)
                    self.scalars.add(
                        {
                            "charts/episodic_return": float(ended["return"]),
                            "charts/episodic_success": float(ended["success"]),
                            f"charts/{msg.sender}/episodic_return": float(ended["return"]),
                            f"charts/{msg.sender}/episodic_success": float(ended["success"]),
                        },
                        learner.counters.env_steps,
                    )
        for ev in receive(self.eval_sub, self.limits, run, self.eval_counters, expect=EvalResult):
            self.scalars.add(
                {
                    f"eval/{ev.camera_set}/success": ev.success_rate,
                    f"eval/{ev.camera_set}/return": ev.mean_return,
                },
                ev.env_step,
            )

    def _publish_weights(self) -> None:
        self.latest = encode(self.learner.weights_message())
        self.transport.publish(keys.weights_key(self.run), self.latest)

    def _row(self, p: Progress) -> dict[str, float | int]:
        rate = self.rate.add(time.monotonic(), p.env_steps)
        return {
            **self.learner.progress_row(p),
            "ingest_steps_per_s_window": math.nan if rate is None else rate,
            **self.episodes.columns(),
        }

    def _write_errors(self) -> dict[str, int]:
        """Failed writes so far (disk full...), for the supervisor's console (heartbeats)."""
        n = {
            "csv_write_errors": self.progress_log.write_errors + self.episode_log.write_errors,
            "tensorboard_write_errors": self.scalars.write_errors,
            "checkpoint_write_errors": self.learner.checkpoint_write_errors,
        }
        return {k: v for k, v in n.items() if v}

    def _checkpoint(self) -> bool:
        t0 = time.monotonic()
        saved = self.learner.save_checkpoint(self.path / "checkpoints")
        if saved is not None:  # a failure was said by save_checkpoint
            log.info("checkpoint %s (%.1f s)", saved, time.monotonic() - t0)
        return saved is not None

    def _final_checkpoint(self, stop: threading.Event) -> None:
        """The last checkpoint holds everything since the one before: on a write error (disk
        full) it is tried again every 5 s for FINAL_CHECKPOINT_RETRY_S when the run ended on
        its own; once only when stopped by a signal (the supervisor's SIGKILL would come next)."""
        deadline = time.monotonic() + FINAL_CHECKPOINT_RETRY_S
        while not self._checkpoint() and not stop.is_set() and time.monotonic() < deadline:
            log.warning("the final checkpoint failed; trying again in 5 s")
            time.sleep(5.0)
