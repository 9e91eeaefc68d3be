"""Actor and evaluator processes: thin shells around `Actor` and `Evaluator`.

`ActorLoop` and `EvaluatorLoop` are the loop bodies (one `tick()` per iteration); the processes
(`run_actor`, `run_evaluator`) and serial mode (deploy/serial.py) drive the same ticks.

Each owns its transport: it subscribes to weights and progress, fetches the latest weights from
the learner's queryable on start (a late joiner acts at once), publishes its chunks or results,
holds a liveliness token and heartbeats once a second.
"""

from __future__ import annotations

import csv
import logging
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from actors.actor import Actor
from actors.evaluator import Evaluator, eval_row
from actors.spool import Spool
from mvd.config import RunConfig, train_cameras
from mvd.runlog import EVAL_COLUMNS, CsvLog, run_dir
from protocol import decode, encode, keys
from protocol.codec import DecodeError, Limits
from protocol.heartbeat import Heartbeats
from protocol.messages import Progress, TransitionChunk, Weights, split_position
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Subscription, Transport
from protocol.trust import LEARNER_SENDER, learner_message_ok
from runtime.process import torch_threads

log = logging.getLogger("mvd.actors")
MAX_ENV_FAILURES = 3
"""Consecutive failed steps after which an actor gives up and exits (to be restarted)."""
FIRST_MATCH_S = 5.0
"""How long an actor's first chunk waits for the learner's subscription to reach it (the
learner's progress can arrive before its transitions subscriber is matched)."""


class _Inbox:
    """Weights and progress subscriptions of a role, decoded, checked against the run
    (`protocol.trust`: from the learner only, no `done` before the budget) and counted."""

    def __init__(self, cfg: RunConfig, transport: Transport) -> None:
        self.run = cfg.run_id
        self.total_steps = cfg.total_steps
        self.transport = transport
        self.limits = Limits(cameras=frozenset(train_cameras(cfg)))
        self.counters = ReceiveCounters()
        self.weights: Subscription = transport.subscribe(
            keys.weights_key(self.run), maxsize=4, newest_wins=True
        )
        self.progress: Subscription = transport.subscribe(
            keys.progress_key(self.run), maxsize=16, newest_wins=True
        )

    def fetch_latest_weights(self, timeout: float) -> Weights | None:
        payload = self.transport.get(keys.latest_weights_key(self.run), timeout=timeout)
        if payload is None:
            return None
        try:
            msg = decode(payload, limits=self.limits, expected_run=self.run, expect=Weights)
        except DecodeError as e:
            self.counters.drop(e.reason, str(e))
            log.warning("latest weights dropped: %s", e)
            return None
        return msg if self._trusted(msg) else None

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
        for msg in receive(self.weights, self.limits, self.run, self.counters, expect=Weights):
            if self._trusted(msg):
                newest = msg  # the last received is the newest
        if newest is not None:
            role.on_weights(newest)
        for p in receive(self.progress, self.limits, self.run, self.counters, expect=Progress):
            if self._trusted(p):
                role.on_progress(p)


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


@dataclass
class _Entry:
    position: int
    payload: bytes
    sent: bool


class Outbox:
    """An actor's encoded chunks, in order, from when they are stepped until the learner's
    checkpoint holds them (`Progress.checkpointed`): those not sent yet (the learner was gone)
    and those sent but not yet in a checkpoint, which a restarted learner lacks (it resumes
    from its checkpoint) and which `resend` publishes again.

    At most `limit` chunks and `max_bytes`: beyond, the oldest sent one is forgotten (counted
    in `unconfirmed_dropped`: lost only if the learner then dies before its next checkpoint),
    else the oldest unsent one (`dropped`: lost). With a `spool` every chunk is on disk too
    until it is forgotten: `restore` takes a predecessor's, unsent."""

    def __init__(self, limit: int, max_bytes: int, spool: Spool | None = None) -> None:
        self.entries: deque[_Entry] = deque()
        self.limit, self.max_bytes = limit, max_bytes
        self.spool = spool
        self.restored = 0
        """Chunks taken from a predecessor's spool."""
        self.nbytes = 0
        self.held = 0
        """Chunks held unsent in all (the learner was gone)."""
        self.sent_held = 0
        self.resent = 0
        self.dropped = 0
        self.unconfirmed_dropped = 0

    def add(self, position: int, payload: bytes, *, sent: bool) -> None:
        while self.entries and (
            len(self.entries) >= self.limit or self.nbytes + len(payload) > self.max_bytes
        ):
            sent_before = next((e for e in self.entries if e.sent), None)
            gone = sent_before or self.entries[0]
            self._forget(gone)
            if gone.sent:
                self.unconfirmed_dropped += 1
            else:
                self.dropped += 1
        self.entries.append(_Entry(position, payload, sent))
        self.nbytes += len(payload)
        self.held += not sent
        if self.spool is not None:
            self.spool.write(position, payload)

    def restore(self) -> int:
        """Take the chunks a predecessor left in the spool, as unsent (the learner drops those
        it has as duplicates); the newest incarnation among them, or -1."""
        if self.spool is None:
            return -1
        newest = -1
        for position, payload in self.spool.load():
            self.entries.append(_Entry(position, payload, sent=False))
            self.nbytes += len(payload)
            self.restored += 1
            newest = max(newest, split_position(position)[0])
        return newest

    def _forget(self, e: _Entry) -> None:
        self.entries.remove(e)
        self.nbytes -= len(e.payload)
        if self.spool is not None:
            self.spool.remove(e.position)

    def clear(self) -> None:
        """Forget every chunk (the run is over)."""
        while self.entries:
            self._forget(self.entries[0])

    def confirm(self, checkpointed: int) -> None:
        """Forget the sent chunks at or before `checkpointed` (a stream position)."""
        while self.entries and self.entries[0].sent and self.entries[0].position <= checkpointed:
            self._forget(self.entries[0])

    def unsent(self) -> int:
        return sum(not e.sent for e in self.entries)

    def room(self, chunk_bytes: int = 2**20) -> int:
        """How many more chunks fit before `add` would forget an unsent one (a chunk counted
        as `chunk_bytes` at most): an actor cut off from its learner steps only while there is
        room, so that partition drops nothing."""
        unsent = self.unsent()
        unsent_bytes = sum(len(e.payload) for e in self.entries if not e.sent)
        return max(0, min(self.limit - unsent, (self.max_bytes - unsent_bytes) // chunk_bytes))

    def send_unsent(self, transport: Transport, key: str) -> int:
        """Publish the chunks not sent yet (oldest first) once the learner subscribes."""
        return self._publish(transport, key, [e for e in self.entries if not e.sent]) or 0

    def resend(self, transport: Transport, key: str, after: int) -> int | None:
        """Publish every chunk past stream position `after` (what the learner has), oldest
        first, sent before or not: a learner back from a restart resumed from its checkpoint.
        The number published; None while nobody subscribes (try again)."""
        return self._publish(transport, key, [e for e in self.entries if e.position > after])

    def _publish(self, transport: Transport, key: str, todo: list[_Entry]) -> int | None:
        """Publish `todo` in order and mark them sent; None (nothing sent) while nobody
        subscribes."""
        if not todo:
            return 0
        if not transport.wait_for_subscribers(key, 5.0):
            return None
        for e in todo:
            transport.publish(key, e.payload)
            self.resent += e.sent
            self.sent_held += not e.sent
            e.sent = True
        return len(todo)

    def counters(self) -> dict[str, int]:
        return {
            "chunks_held": self.held,
            "chunks_held_sent": self.sent_held,
            "chunks_held_dropped": self.dropped,
            "chunks_resent": self.resent,
            "chunks_unconfirmed": len(self.entries),
            "chunks_unconfirmed_dropped": self.unconfirmed_dropped,
            "chunks_restored": self.restored,
            "spool_errors": self.spool.errors if self.spool is not None else 0,
        }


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
    one chunk unless paused (the rate limiter) or waiting for weights; while the learner is
    unreachable it steps on within those bounds and the outbox's room, holding the chunks,
    which go to the learner in order when it is back (`_partitioned`). `wait_s`: how long a tick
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
        spool = None
        if cfg.actor.spool:
            where = (
                Path(cfg.actor.spool_dir) / cfg.run_id
                if cfg.actor.spool_dir
                else run_dir(cfg.runs_dir, cfg.run_id) / "spool"
            )
            spool = Spool(where / actor.name)
        self.outbox = Outbox(cfg.actor.outbox_chunks, cfg.actor.outbox_mib * 2**20, spool)
        if spool is not None and (newest := self.outbox.restore()) >= 0:
            # a predecessor's chunks go first; ours must follow theirs in the stream
            actor.continue_after(newest)
            log.info(
                "%s: %d chunk(s) of its predecessor from %s, sent first (incarnation %d)",
                actor.name,
                self.outbox.restored,
                spool.folder,
                actor.incarnation,
            )
        self._losses_handled = 0
        """`watch.losses` up to which the learner's return has been handled (`_resync`)."""
        self._back: tuple[float, Progress | None] | None = None
        """(when, the progress then) since the learner is back and not yet resynced."""
        self._partition_since: float | None = None
        """When the learner became unreachable (None: it is reachable)."""
        self._published = False
        """Whether this process has published a chunk (the first waits `FIRST_MATCH_S`)."""
        w = self.inbox.fetch_latest_weights(timeout=10.0)
        if w is not None:
            actor.on_weights(w)

    def tick(self) -> bool:
        """One iteration; False once the learner has said `done` (the actor's work is over)."""
        actor, inbox, beats, out = self.actor, self.inbox, self.beats, self.outbox
        inbox.poll(actor)
        p = actor.progress
        if p is not None and p.done:  # its final checkpoint holds what the run needs
            out.clear()
            return False
        if p is not None and (confirmed := p.checkpointed.get(actor.name)) is not None:
            out.confirm(confirmed)
        if self.watch.gone():
            return self._partitioned(p)
        if self._partition_since is not None:
            spell = time.monotonic() - self._partition_since
            log.info(
                "%s: back after %.0f s partitioned: %d chunk(s) held for the learner",
                actor.name,
                spell,
                out.unsent(),
            )
            self._partition_since = None
        if self.watch.losses > self._losses_handled and not self._resync(p):
            self._wait("resending")
            return True
        if out.unsent():
            if n := out.send_unsent(self.transport, self.key):
                log.info("%s: learner back: sent %d held chunk(s)", actor.name, n)
            if out.unsent():  # nobody subscribes yet: a new chunk must not overtake them
                self._wait("learner_unreachable")
                return True
        if p is None or actor.paused() or actor.waiting_for_weights():
            self._wait("paused" if p else "waiting")
            return True
        chunk = _step_bounded(actor, self.cfg.actor.step_timeout_s)
        if chunk is not None:
            payload = encode(chunk, codec=self.cfg.network.codec)
            # the learner went while this chunk was stepped, or its subscription is gone
            # already (it closes before the token's loss reaches us): keep it
            watch = self.watch
            match_s = 0.0 if self._published else FIRST_MATCH_S
            away = watch.gone() or (
                watch.seen and not self.transport.wait_for_subscribers(self.key, match_s)
            )
            if away:
                log.warning("%s: learner unreachable: holding chunks", actor.name)
            else:
                self.transport.publish(self.key, payload)
                self._published = True
            out.add(chunk.position, payload, sent=not away)
        beats.beat(
            "running",
            {
                "env_steps": actor.env_steps,
                "episodes": actor.episodes,
                **out.counters(),
                **inbox.drops(),
            },
        )
        return True

    def _partitioned(self, p: Progress | None) -> bool:
        """The learner is unreachable (crashed, stopped, or a partition between the hosts):
        step on into the outbox, unsent, within the run's bounds (the rate limiter's max_ahead
        past the last progress, the outbox's room: `Outbox.room`), so that nothing stepped is
        ever dropped; the chunks go to the learner, in order, when it is back."""
        actor, out = self.actor, self.outbox
        if self._partition_since is None:
            self._partition_since = time.monotonic()
            log.warning(
                "%s: partitioned: the learner is unreachable; stepping on within "
                "max_ahead=%d env steps, its chunks held (room for %d)",
                actor.name,
                self.cfg.learner.max_ahead,
                out.room(),
            )
        if p is None or actor.paused() or actor.waiting_for_weights() or out.room() < 1:
            self._wait("learner_unreachable")
            return True
        chunk = _step_bounded(actor, self.cfg.actor.step_timeout_s)
        if chunk is not None:
            out.add(chunk.position, encode(chunk, codec=self.cfg.network.codec), sent=False)
        self.beats.beat(
            "partitioned",
            {
                "env_steps": actor.env_steps,
                "episodes": actor.episodes,
                **out.counters(),
                **self.inbox.drops(),
            },
        )
        return True

    def _wait(self, status: str) -> None:
        self.beats.beat(
            status,
            {"env_steps": self.actor.env_steps, **self.outbox.counters(), **self.inbox.drops()},
        )
        self.inbox.poll(self.actor, wait_s=self.wait_s)

    def _resync(self, p: Progress | None) -> bool:
        """The learner is back after its token was gone: a restarted one resumed from its
        checkpoint, a frozen or cut-off one kept what it had. Once a progress message arrives
        from it (`received`: what it has of ours), resend everything after that; True when
        done (also after `actor.resync_wait_s` without progress: then only the unsent chunks
        go)."""
        now = time.monotonic()
        if self._back is None:
            self._back = (now, p)
        since, stale = self._back
        if p is not None and p is not stale:
            after = p.received.get(self.actor.name, -1)
            n = self.outbox.resend(self.transport, self.key, after)
            if n is None:
                return False  # nobody subscribes yet
            if n:
                log.info("%s: learner back: sent %d chunk(s) it lacked", self.actor.name, n)
        elif now - since < self.cfg.actor.resync_wait_s:
            return False
        else:
            log.warning(
                "%s: learner back but silent for %.0f s: sending only the chunks held",
                self.actor.name,
                now - since,
            )
        self._losses_handled, self._back = self.watch.losses, None
        return True

    def close(self) -> None:
        actor = self.actor
        try:  # the final counts (the fault suite compares produced with ingested steps)
            self.beats.beat(
                "stopped",
                {
                    "env_steps": actor.env_steps,
                    "episodes": actor.episodes,
                    **self.outbox.counters(),
                    **self.inbox.drops(),
                },
                force=True,
            )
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
    loop = EvaluatorLoop(
        cfg,
        cameras,
        transport,
        follow=follow,
        write_csv=write_csv,
        fail_schedule=fail_schedule,
        name=name,
    )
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
        self.eval_log = CsvLog(run_dir(cfg.runs_dir, cfg.run_id) / "eval.csv", EVAL_COLUMNS)
        # A following evaluator that writes the run's eval.csv goes on with its schedule there.
        past = self._past_rows() if follow and write_csv else []
        self.ev = ev = Evaluator(cfg, cameras, fail_schedule=fail_schedule, name=name, past=past)
        self.inbox = _Inbox(cfg, transport)
        self.beats = Heartbeats(transport, cfg.run_id, "evaluator", ev.name)
        self.results: list[Any] = []
        w = self.inbox.fetch_latest_weights(timeout=10.0)
        if w is not None:
            ev.on_weights(w)

    def _past_rows(self) -> list[dict[str, str]]:
        try:
            return self.eval_log.read()
        except (OSError, csv.Error, UnicodeDecodeError) as e:  # the schedule starts afresh
            log.warning("%s unreadable (%s): evaluating as a new run", self.eval_log.path, e)
            return []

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
                ev.camera_set,
                r.env_step,
                r.success_rate,
                r.mean_return,
            )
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
