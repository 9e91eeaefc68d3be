"""Actor and evaluator processes: thin shells around `Actor` and `Evaluator`.

`ActorLoop` and `EvaluatorLoop` are the loop bodies (one `tick()` per iteration); the processes
(`run_actor`, `run_evaluator`) and serial mode (deploy/serial.py) drive the same ticks.

Each owns its transport: it subscribes to weights and progress, fetches the latest weights from
the learner's queryable on start (a late joiner acts at once), publishes its chunks or results,
holds a liveliness token and heartbeats once a second.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import deque
from typing import Any

from actors.actor import Actor
from actors.evaluator import Evaluator, eval_row
from mvd.config import RunConfig, train_cameras
from mvd.process import torch_threads
from mvd.runlog import EVAL_COLUMNS, CsvLog, run_dir
from protocol import decode, encode, keys
from protocol.codec import DecodeError, Limits
from protocol.heartbeat import Heartbeats
from protocol.messages import Progress, TransitionChunk, Weights
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Subscription, Transport
from protocol.trust import LEARNER_SENDER, learner_message_ok

log = logging.getLogger("mvd.actors")
MAX_ENV_FAILURES = 3
"""Consecutive failed steps after which an actor gives up and exits (to be restarted)."""
MAX_HELD_CHUNKS = 1000
"""Chunks an actor keeps while the learner is gone (it stops stepping, so few are needed)."""


class _Inbox:
    """Weights and progress subscriptions of a role, decoded, checked against the run
    (`protocol.trust`: from the learner only, no `done` before the budget) and counted."""

    def __init__(self, cfg: RunConfig, transport: Transport) -> None:
        self.run = cfg.run_id
        self.total_steps = cfg.total_steps
        self.transport = transport
        self.limits = Limits(cameras=frozenset(train_cameras(cfg)))
        self.counters = ReceiveCounters()
        self.weights: Subscription = transport.subscribe(keys.weights_key(self.run), maxsize=4)
        self.progress: Subscription = transport.subscribe(keys.progress_key(self.run), maxsize=16)

    def fetch_latest_weights(self, timeout: float) -> Weights | None:
        payload = self.transport.get(keys.latest_weights_key(self.run), timeout=timeout)
        if payload is None:
            return None
        try:
            msg = decode(payload, limits=self.limits, expected_run=self.run)
        except DecodeError as e:
            self.counters.drop(e.reason, str(e))
            log.warning("latest weights dropped: %s", e)
            return None
        if not isinstance(msg, Weights) or not self._trusted(msg):
            return None
        return msg

    def drops(self) -> dict[str, int]:
        """What this inbox dropped, by reason (`dropped_<reason>`, for heartbeats)."""
        return {f"dropped_{k}": v for k, v in self.counters.dropped.items()}

    def _trusted(self, msg: Weights | Progress) -> bool:
        return learner_message_ok(msg, self.counters, total_steps=self.total_steps)

    def poll(self, role: Any, wait_s: float = 0.0) -> None:
        """Deliver new weights (the newest only) and progress to `role`."""
        if wait_s and not len(self.weights) and not len(self.progress):
            time.sleep(wait_s)
        newest: Weights | None = None
        for msg in receive(self.weights, self.limits, self.run, self.counters):
            if isinstance(msg, Weights) and self._trusted(msg):
                newest = msg  # the last received is the newest
        if newest is not None:
            role.on_weights(newest)
        for msg in receive(self.progress, self.limits, self.run, self.counters):
            if isinstance(msg, Progress) and self._trusted(msg):
                role.on_progress(msg)


class LearnerWatch:
    """Whether the learner is reachable, from its liveliness token: `gone()` once a token seen
    has vanished (a crash, a stop, a frozen learner after the lease) until one is back. Never
    seen (a transport without a learner, as in tests): not gone, as before."""

    def __init__(self, transport: Transport, run: str) -> None:
        self.seen = False
        self.alive = False
        self.losses = 0
        self.back_at = 0.0
        key = keys.alive_key(run, "learner", LEARNER_SENDER)
        self.handle = transport.watch_liveliness(key, self._on_change)

    def _on_change(self, _key: str, alive: bool) -> None:
        if alive and not self.alive:
            self.back_at = time.monotonic()
        elif not alive and self.alive:
            self.losses += 1
        self.seen = self.seen or alive
        self.alive = alive

    def gone(self) -> bool:
        return self.seen and not self.alive

    def close(self) -> None:
        self.handle.close()


class HeldChunks:
    """Encoded chunks not sent while the learner is gone: kept in order (at most `limit`, the
    oldest dropped beyond and counted in `dropped`) and sent when a learner is back."""

    def __init__(self, limit: int = MAX_HELD_CHUNKS) -> None:
        self.queue: deque[bytes] = deque()
        self.limit = limit
        self.held = 0
        """Chunks held in all."""
        self.sent = 0
        self.dropped = 0

    def hold(self, payload: bytes) -> None:
        if len(self.queue) >= self.limit:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(payload)
        self.held += 1

    def send(self, transport: Transport, key: str) -> int:
        """Publish every held chunk (oldest first) once the learner subscribes; the number sent."""
        if not self.queue or not transport.wait_for_subscribers(key, 5.0):
            return 0
        n = 0
        while self.queue:
            transport.publish(key, self.queue.popleft())
            n += 1
        self.sent += n
        return n

    def counters(self) -> dict[str, int]:
        return {"chunks_held": self.held, "chunks_held_sent": self.sent,
                "chunks_held_dropped": self.dropped}  # fmt: skip


class StepTimeoutError(Exception):
    """An env step took longer than `actor.step_timeout_s`."""


def _raise_timeout(_signum: int, _frame: object) -> None:
    raise StepTimeoutError


def _step_bounded(actor: Actor, timeout_s: float) -> TransitionChunk | None:
    """`actor.step()`, with a hung or crashing simulator replaced by a fresh env (the episode
    in progress is lost; the learner sees the next chunk start a new episode)."""
    main = threading.current_thread() is threading.main_thread()
    if main:
        previous = signal.signal(signal.SIGALRM, _raise_timeout)
        signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        chunk = actor.step()
        actor.env_failures = 0
        return chunk
    except StepTimeoutError:
        log.error("%s: env step exceeded %.0f s: restarting the env", actor.name, timeout_s)
    except Exception:
        if actor.env_failures >= MAX_ENV_FAILURES:
            raise  # not the simulator's fault: let the supervisor restart the process
        log.exception("%s: env step failed: restarting the env", actor.name)
    finally:
        if main:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
    actor.env_failures += 1
    actor.restart_env()
    return None


def run_actor(
    cfg: RunConfig,
    index: int,
    transport: Transport,
    stop: threading.Event,
    *,
    incarnation: int = 0,
) -> Actor:
    """The actor process's loop: `ActorLoop.tick()` until the learner says `done` or `stop`."""
    torch_threads(cfg.actor.threads)
    loop = ActorLoop(cfg, index, transport, incarnation=incarnation)
    try:
        while not stop.is_set() and loop.tick():
            pass
    finally:
        loop.close()
    return loop.actor


class ActorLoop:
    """An actor's loop body over a transport: `tick()` polls weights and progress, then steps
    one chunk unless paused (the rate limiter), waiting for weights or the learner is gone
    (chunks stepped meanwhile are held and sent when it is back). `wait_s`: how long a tick
    that cannot step waits for messages (serial mode: 0, deterministic)."""

    def __init__(
        self,
        cfg: RunConfig,
        index: int,
        transport: Transport,
        *,
        incarnation: int = 0,
        wait_s: float = 0.05,
    ) -> None:
        self.cfg, self.transport, self.wait_s = cfg, transport, wait_s
        self.actor = actor = Actor(cfg, index, incarnation=incarnation)
        self.inbox = _Inbox(cfg, transport)
        self.beats = Heartbeats(transport, cfg.run_id, "actor", actor.name)
        self.key = keys.transitions_key(cfg.run_id, actor.name)
        self.watch = LearnerWatch(transport, cfg.run_id)
        self.held = HeldChunks()
        w = self.inbox.fetch_latest_weights(timeout=10.0)
        if w is not None:
            actor.on_weights(w)

    def tick(self) -> bool:
        """One iteration; False once the learner has said `done` (the actor's work is over)."""
        actor, inbox, beats, held = self.actor, self.inbox, self.beats, self.held
        inbox.poll(actor)
        p = actor.progress
        if p is not None and p.done:
            return False
        if self.watch.gone():  # no step while nobody ingests it: it would be lost
            beats.beat("learner_unreachable", {"env_steps": actor.env_steps,
                                               **held.counters(), **inbox.drops()})  # fmt: skip
            inbox.poll(actor, wait_s=self.wait_s)
            return True
        if held.queue:
            n = held.send(self.transport, self.key)
            if n:
                log.info("%s: learner back: sent %d held chunk(s)", actor.name, n)
        if p is None or actor.paused() or actor.waiting_for_weights():
            beats.beat("paused" if p else "waiting",
                       {"env_steps": actor.env_steps, **inbox.drops()})  # fmt: skip
            inbox.poll(actor, wait_s=self.wait_s)
            return True
        chunk = _step_bounded(actor, self.cfg.actor.step_timeout_s)
        if chunk is not None:
            payload = encode(chunk, codec=self.cfg.network.codec)
            # the learner went while this chunk was stepped, or its subscription is gone
            # already (it closes before the token's loss reaches us): keep it
            watch = self.watch
            if watch.gone() or (
                watch.seen and not self.transport.wait_for_subscribers(self.key, 0)
            ):
                held.hold(payload)
                log.warning("%s: learner unreachable: holding chunks", actor.name)
            else:
                self.transport.publish(self.key, payload)
        beats.beat("running", {"env_steps": actor.env_steps, "episodes": actor.episodes,
                               **held.counters(), **inbox.drops()})  # fmt: skip
        return True

    def close(self) -> None:
        actor = self.actor
        try:  # the final counts (the fault suite compares produced with ingested steps)
            self.beats.beat("stopped", {"env_steps": actor.env_steps, "episodes": actor.episodes,
                                        **self.held.counters(), **self.inbox.drops()},
                            force=True)  # fmt: skip
        except Exception:
            log.warning("%s: final heartbeat not sent", actor.name, exc_info=True)
        self.watch.close()
        self.beats.close()
        actor.close()


def run_evaluator(
    cfg: RunConfig,
    cameras: tuple[str, ...],
    transport: Transport,
    stop: threading.Event,
    *,
    follow: bool = True,
    write_csv: bool = True,
    fail_schedule: str | None = None,
    name: str | None = None,
) -> list[Any]:
    """Evaluate `cameras` whenever due; with `follow=False`, once on the latest weights.
    `fail_schedule` (None: `cfg.evaluator.fail_schedule`): cameras failing during episodes.
    `name` (None: `eval-<camera set>`, what `up`'s supervisor expects of its own evaluators):
    the sender id in heartbeats, liveliness and eval.csv."""
    torch_threads(cfg.actor.threads)
    loop = EvaluatorLoop(cfg, cameras, transport, follow=follow, write_csv=write_csv,
                         fail_schedule=fail_schedule, name=name)  # fmt: skip
    try:
        while not stop.is_set() and loop.tick():
            pass
    finally:
        loop.close()
    return loop.results


class EvaluatorLoop:
    """An evaluator's loop body over a transport: `tick()` polls weights and progress (waiting
    up to `wait_s` for them; serial mode: 0) and evaluates when due (`run_evaluator`)."""

    def __init__(
        self,
        cfg: RunConfig,
        cameras: tuple[str, ...],
        transport: Transport,
        *,
        follow: bool = True,
        write_csv: bool = True,
        fail_schedule: str | None = None,
        name: str | None = None,
        wait_s: float = 0.1,
    ) -> None:
        self.cfg, self.transport = cfg, transport
        self.follow, self.write_csv, self.wait_s = follow, write_csv, wait_s
        self.ev = ev = Evaluator(cfg, cameras, fail_schedule=fail_schedule, name=name)
        self.inbox = _Inbox(cfg, transport)
        self.beats = Heartbeats(transport, cfg.run_id, "evaluator", ev.name)
        self.eval_log = CsvLog(run_dir(cfg.runs_dir, cfg.run_id) / "eval.csv", EVAL_COLUMNS)
        self.results: list[Any] = []
        w = self.inbox.fetch_latest_weights(timeout=10.0)
        if w is not None:
            ev.on_weights(w)

    def tick(self) -> bool:
        """One iteration; False when its work is over (the final evaluation is done, or the one
        evaluation of `follow=False`)."""
        ev, beats = self.ev, self.beats
        self.inbox.poll(ev, wait_s=self.wait_s)
        if ev.due() or (not self.follow and ev.policy_version > 0 and ev.progress is not None):
            beats.beat("evaluating", {"evaluations": ev.evaluations})
            r = ev.evaluate(
                on_step=lambda: beats.beat("evaluating", {"evaluations": ev.evaluations})
            )
            self.results.append(r)
            self.transport.publish(keys.eval_key(self.cfg.run_id, ev.camera_set), encode(r))
            if self.write_csv:
                self.eval_log.append(eval_row(r))
            log.info(
                "%s at %d env steps: success %.2f, return %.2f",
                ev.camera_set, r.env_step, r.success_rate, r.mean_return,
            )  # fmt: skip
            if not self.follow:
                return False
        if ev.progress is not None and ev.progress.done and not ev.due():
            return False
        log_errors = self.eval_log.write_errors
        errors = {"csv_write_errors": log_errors} if log_errors else {}
        beats.beat("idle", {"evaluations": ev.evaluations, **self.inbox.drops(), **errors})
        return True

    def close(self) -> None:
        self.beats.close()
        self.ev.close()
