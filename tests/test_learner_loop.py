"""The learner's loop body (`learner.worker.LearnerLoop`) ticked in-process, on a clock the test
moves: what the process does between updates, without a process."""

from __future__ import annotations

import csv
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from learner import worker
from learner.worker import (
    DONE_LINGER_S,
    DONE_WAIT_S,
    PROGRESS_EVERY_S,
    ROW_EVERY_S,
    LearnerLoop,
)
from mvd.config import preset
from protocol import decode, keys
from protocol.messages import Heartbeat, Progress
from protocol.transport import InProcessBus, InProcessTransport


class Clock:
    """`time` for learner.worker: monotonic time moves only when the test (or a sleep) says."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    fake = SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep, time=time.time)
    monkeypatch.setattr(worker, "time", fake)
    return c


def test_progress_rows_keep_coming_when_every_tick_is_slower_than_the_publish_period(
    tmp_path: Path, clock: Clock
) -> None:
    """Every tick takes 0.6 s (> PROGRESS_EVERY_S, as a 1 s update does): progress goes out on
    every tick, and progress.csv still gets a row every ROW_EVERY_S (the publish used to reset
    the row timer, so slow updates wrote rows only with logged stats)."""
    cfg = preset("smoke", runs_dir=str(tmp_path), run_id="r")
    transport = InProcessTransport()
    sub = transport.subscribe(keys.progress_key("r"), maxsize=1000)
    loop = LearnerLoop(cfg, transport, resume=False)
    tick_s = 0.6
    assert tick_s > PROGRESS_EVERY_S
    ticks = 25
    try:
        for _ in range(ticks):
            loop.tick()  # no data: no update, a 5 ms wait
            clock.now += tick_s
    finally:
        loop.close()
    span = ticks * (tick_s + loop.idle_s)
    written = rows(tmp_path / "r" / "progress.csv")
    # one row per ROW_EVERY_S of the span, plus the final row of close()
    assert len(written) >= int(span / ROW_EVERY_S), (len(written), span)
    assert len(written) <= int(span / ROW_EVERY_S) + 2
    assert len(sub) >= ticks  # progress was published on every tick


def test_a_learner_that_cannot_start_releases_the_run_lock(tmp_path: Path) -> None:
    """No checkpoint of the run reads: the start fails and the run is not left "live" (its
    learner.lock is free again for status, evaluate and the next start), at once, not when
    the half-built loop is collected (the traceback kept here still refers to it)."""
    from mvd.checkpoint import NoReadableCheckpointError
    from mvd.runlog import LEARNER_LOCK
    from runtime.locks import try_lock

    cfg = preset("smoke", runs_dir=str(tmp_path), run_id="r")
    ckpts = tmp_path / "r" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "learner-0000000010.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(NoReadableCheckpointError) as failed:
        LearnerLoop(cfg, InProcessTransport(), resume=True)
    lock = try_lock(tmp_path / "r" / LEARNER_LOCK)
    assert lock is not None, failed.traceback[-1]
    lock.close()


def test_past_its_budget_the_learner_stays_up_until_its_actors_and_evaluators_have_gone(
    tmp_path: Path, clock: Clock
) -> None:
    """`done` goes out until the last actor and evaluator has gone (an evaluator's final
    evaluation reaches TensorBoard and the supervisor through the learner's router), then
    DONE_LINGER_S more; other roles are not waited for, and the wait is bounded."""
    cfg = preset("smoke", runs_dir=str(tmp_path), run_id="r")
    bus = InProcessBus()
    others = InProcessTransport(bus)
    actor = others.declare_token(keys.alive_key("r", "actor", "actor0"))
    evaluator = others.declare_token(keys.alive_key("r", "evaluator", "eval-all"))
    others.declare_token(keys.alive_key("r", "policy_server", "server"))  # stays: not waited for
    progress = others.subscribe(keys.progress_key("r"), maxsize=1000)
    loop = LearnerLoop(cfg, InProcessTransport(bus), resume=False)
    try:
        loop.learner.counters.env_steps = cfg.total_steps  # the budget spent, no update owed
        loop.tick()
        assert loop.learner.done and not loop.finished
        clock.now += 60  # long past the old fixed 2 s grace
        loop.tick()
        assert not loop.finished
        actor.close()  # the actor saw `done` and left
        loop.tick()
        assert not loop.finished  # the evaluator makes its final evaluation
        evaluator.close()
        loop.tick()
        assert not loop.finished  # what it sent last may still be on its way
        clock.now += DONE_LINGER_S
        loop.tick()
        assert loop.finished
    finally:
        loop.close()
    sent = [decode(s.payload) for s in progress.drain()]
    assert sent and all(isinstance(p, Progress) and p.done for p in sent[1:])

    stuck = preset("smoke", runs_dir=str(tmp_path), run_id="s")
    hung = others.declare_token(keys.alive_key("s", "evaluator", "eval-all"))  # never goes
    loop = LearnerLoop(stuck, InProcessTransport(bus), resume=False)
    try:
        loop.learner.counters.env_steps = stuck.total_steps
        loop.tick()
        clock.now += DONE_WAIT_S - 1
        loop.tick()
        assert not loop.finished
        clock.now += 1
        assert loop.finished  # the wait is bounded
    finally:
        loop.close()
        hung.close()


@pytest.mark.timeout(90)
def test_heartbeats_keep_their_period_through_a_30_s_update(tmp_path: Path) -> None:
    """An update that takes 30 s (an MVD update on one slow core takes 10): the learner's
    heartbeats come from their own thread, one a second all through it, with `loop_s` counting
    how long the loop has been away; the supervisor's silence limit (15 s) is never reached."""
    cfg = preset("smoke", runs_dir=str(tmp_path), run_id="r")
    transport = InProcessTransport()
    sub = transport.subscribe(keys.heartbeat_key("r", "learner", "learner"), maxsize=1000)
    loop = LearnerLoop(cfg, transport, resume=False)
    calls = []

    def slow_update() -> None:  # a fake for the update: this test is about the heartbeat
        calls.append(1)
        if len(calls) == 1:
            time.sleep(30.0)

    loop.learner.maybe_update = slow_update  # type: ignore[method-assign]
    try:
        loop.tick()  # the loop's first beat comes after this tick's 30 s update
        got = [decode(s.payload) for s in sub.drain()]
    finally:
        loop.close()
    beats = [m for m in got if isinstance(m, Heartbeat)]
    assert [b.seq for b in beats] == list(range(1, len(beats) + 1))
    # the ones before the tick's own report (which may go out between the tick and the drain)
    during = [b for b in beats if b.status == "starting"]
    assert len(during) >= 28, [(b.seq, b.status, b.counters) for b in beats]
    loop_s = [b.counters["loop_s"] for b in during]
    assert loop_s == sorted(loop_s) and loop_s[-1] >= 28, loop_s
    assert {b.status for b in beats[len(during) :]} <= {"running"}
