"""Actor and evaluator processes: thin shells around `Actor` and `Evaluator`.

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
    torch_threads(cfg.actor.threads)
    actor = Actor(cfg, index, incarnation=incarnation)
    inbox = _Inbox(cfg, transport)
    beats = Heartbeats(transport, cfg.run_id, "actor", actor.name)
    key = keys.transitions_key(cfg.run_id, actor.name)
    watch = LearnerWatch(transport, cfg.run_id)
    held = HeldChunks()
    w = inbox.fetch_latest_weights(timeout=10.0)
    if w is not None:
        actor.on_weights(w)
    try:
        while not stop.is_set():
            inbox.poll(actor)
            p = actor.progress
            if p is not None and p.done:
                break
            if watch.gone():  # no step while nobody ingests it: it would be lost
                beats.beat("learner_unreachable", {"env_steps": actor.env_steps,
                                                   **held.counters(), **inbox.drops()})  # fmt: skip
                inbox.poll(actor, wait_s=0.05)
                continue
            if held.queue:
                n = held.send(transport, key)
                if n:
                    log.info("%s: learner back: sent %d held chunk(s)", actor.name, n)
            if p is None or actor.paused() or actor.waiting_for_weights():
                beats.beat("paused" if p else "waiting",
                           {"env_steps": actor.env_steps, **inbox.drops()})  # fmt: skip
                inbox.poll(actor, wait_s=0.05)
                continue
            chunk = _step_bounded(actor, cfg.actor.step_timeout_s)
            if chunk is not None:
                payload = encode(chunk, codec=cfg.network.codec)
                # the learner went while this chunk was stepped, or its subscription is
                # gone already (it closes before the token's loss reaches us): keep it
                if watch.gone() or (watch.seen and not transport.wait_for_subscribers(key, 0)):
                    held.hold(payload)
                    log.warning("%s: learner unreachable: holding chunks", actor.name)
                else:
                    transport.publish(key, payload)
            beats.beat("running", {"env_steps": actor.env_steps, "episodes": actor.episodes,
                                   **held.counters(), **inbox.drops()})  # fmt: skip
    finally:
        try:  # the final counts (the fault suite compares produced with ingested steps)
            beats.beat("stopped", {"env_steps": actor.env_steps, "episodes": actor.episodes,
                                   **held.counters(), **inbox.drops()}, force=True)  # fmt: skip
        except Exception:
            log.warning("%s: final heartbeat not sent", actor.name, exc_info=True)
        watch.close()
        beats.close()
        actor.close()
    return actor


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
    ev = Evaluator(cfg, cameras, fail_schedule=fail_schedule, name=name)
    inbox = _Inbox(cfg, transport)
    beats = Heartbeats(transport, cfg.run_id, "evaluator", ev.name)
    eval_log = CsvLog(run_dir(cfg.runs_dir, cfg.run_id) / "eval.csv", EVAL_COLUMNS)
    results = []
    w = inbox.fetch_latest_weights(timeout=10.0)
    if w is not None:
        ev.on_weights(w)
    try:
        while not stop.is_set():
            inbox.poll(ev, wait_s=0.1)
            if ev.due() or (not follow and ev.policy_version > 0 and ev.progress is not None):
                beats.beat("evaluating", {"evaluations": ev.evaluations})
                r = ev.evaluate(
                    on_step=lambda: beats.beat("evaluating", {"evaluations": ev.evaluations})
                )
                results.append(r)
                transport.publish(keys.eval_key(cfg.run_id, ev.camera_set), encode(r))
                if write_csv:
                    eval_log.append(eval_row(r))
                log.info(
                    "%s at %d env steps: success %.2f, return %.2f",
                    ev.camera_set, r.env_step, r.success_rate, r.mean_return,
                )  # fmt: skip
                if not follow:
                    break
            if ev.progress is not None and ev.progress.done and not ev.due():
                break
            errors = {"csv_write_errors": eval_log.write_errors} if eval_log.write_errors else {}
            beats.beat("idle", {"evaluations": ev.evaluations, **inbox.drops(), **errors})
    finally:
        beats.close()
        ev.close()
    return results
