"""What a role receives is checked against the run before use (issue 17): weights and progress
only from the learner, no `done` before the budget; per-subscription overflow counts."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import pytest

from actors.actor import Actor
from actors.worker import _Inbox, run_actor
from learner.core import Learner
from learner.worker import LearnerLoop
from mvd.config import RunConfig, preset
from protocol import InProcessBus, InProcessTransport, ReceiveCounters, encode, keys, receive
from protocol.messages import Heartbeat, Progress, TransitionChunk
from protocol.transport import Sample, Subscription
from protocol.trust import learner_message_ok

pytestmark = pytest.mark.timeout(120)


def smoke(tmp_path: Path) -> RunConfig:
    return preset("smoke", runs_dir=str(tmp_path), total_steps=500)


def progress(cfg: RunConfig, **change: object) -> Progress:
    p = Learner(cfg, Actor(cfg, 0).spec).progress_message({})
    return dataclasses.replace(p, **change)  # type: ignore[arg-type]


def test_one_counter_over_two_subscriptions_counts_each_overflow_once() -> None:
    subs = [Subscription(f"mvd/r/x{i}", maxsize=2) for i in range(2)]
    for sub in subs:
        for k in range(5):  # 3 lost to overflow in each
            sub.push(Sample(sub.key_expr, b"%d" % k))
    counters = ReceiveCounters()
    for _ in range(4):  # a role polls both in turn, again and again
        for sub in subs:
            receive(sub, None, "r", counters, expect=Progress)
    assert counters.dropped["overflow"] == 6  # not a multiple of it (53,635 for 17 seen)


def test_progress_and_weights_only_from_the_learner_and_done_only_at_the_budget(
    tmp_path: Path,
) -> None:
    cfg = smoke(tmp_path)
    counters = ReceiveCounters()
    real = progress(cfg)
    assert learner_message_ok(real, counters, total_steps=cfg.total_steps)
    assert not learner_message_ok(
        dataclasses.replace(real, sender="actor0"), counters, total_steps=cfg.total_steps
    )
    fake_done = dataclasses.replace(real, done=True, env_steps=100)
    assert not learner_message_ok(fake_done, counters, total_steps=cfg.total_steps)
    at_budget = dataclasses.replace(real, done=True, env_steps=cfg.total_steps)
    assert learner_message_ok(at_budget, counters, total_steps=cfg.total_steps)
    assert counters.dropped == {"not_from_learner": 1, "implausible_done": 1}


def test_a_fake_done_does_not_stop_an_actor(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    bus = InProcessBus()
    transport, attacker = InProcessTransport(bus), InProcessTransport(bus)
    stop = threading.Event()
    chunks = attacker.subscribe(keys.transitions_all_key(cfg.run_id), maxsize=10_000)
    out: list[Actor] = []
    t = threading.Thread(target=lambda: out.append(run_actor(cfg, 0, transport, stop)))
    t.start()
    try:
        learner = Learner(cfg, Actor(cfg, 0).spec)
        real = dataclasses.replace(learner.progress_message({}), allowed_env_steps=10**6)
        weights = encode(learner.weights_message())  # past init_steps it would wait for them
        deadline = time.monotonic() + 60
        while not len(chunks) and time.monotonic() < deadline:  # as a learner does, until the
            attacker.publish(keys.progress_key(cfg.run_id), encode(real))  # actor listens
            attacker.publish(keys.weights_key(cfg.run_id), weights)
            time.sleep(0.1)
        assert len(chunks) > 0  # it steps on the real progress
        fakes = [
            dataclasses.replace(real, done=True, seq=99),
            dataclasses.replace(real, sender="evil", done=True, env_steps=500),
        ]
        for fake in fakes:
            attacker.publish(keys.progress_key(cfg.run_id), encode(fake))
        seen = len(chunks)
        while len(chunks) < seen + 2 and time.monotonic() < deadline and t.is_alive():
            time.sleep(0.05)  # two more chunks: it read its progress after the fakes came
        assert t.is_alive()  # a trusted `done` would have ended run_actor
        assert len(chunks) >= seen + 2
    finally:
        stop.set()
        t.join(30)
    assert not t.is_alive()
    assert out and out[0].progress is not None and not out[0].progress.done


def test_a_well_formed_message_of_another_kind_on_a_key_is_counted_and_dropped(
    tmp_path: Path,
) -> None:
    """Each key carries one kind: a heartbeat of this run on the learner's transitions and
    evaluation keys, or on an actor's weights and progress keys, is a "wrong_type" drop that
    the progress reports, not a message skipped without a trace (they used to be)."""
    cfg = smoke(tmp_path)
    run = cfg.run_id
    bus = InProcessBus()
    rogue = InProcessTransport(bus)
    beat = encode(
        Heartbeat(
            run_id=run, sender="a0", seq=0, role="actor", process_id="a0", pid=1, status="running"
        )
    )
    progress_sub = rogue.subscribe(keys.progress_key(run), maxsize=100)
    loop = LearnerLoop(cfg, InProcessTransport(bus), resume=False, progress_every_s=0)
    try:
        rogue.publish(keys.transitions_key(run, "actor0"), beat)
        rogue.publish(keys.eval_key(run, "all"), beat)
        loop.tick()
    finally:
        loop.close()
    assert loop.counters.dropped == {"wrong_type": 1}
    assert loop.eval_counters.dropped == {"wrong_type": 1}
    assert loop.learner.counters.env_steps == 0
    published = receive(progress_sub, None, run, ReceiveCounters(), expect=Progress)
    assert published and published[-1].drops["wrong_type"] == 1

    inbox = _Inbox(cfg, InProcessTransport(bus))
    got: list[object] = []
    role = type("Role", (), {"on_weights": got.append, "on_progress": got.append})()
    rogue.publish(keys.weights_key(run), beat)
    rogue.publish(keys.progress_key(run), beat)
    inbox.poll(role)
    assert got == [] and inbox.counters.dropped == {"wrong_type": 2}


def first_chunk(actor: Actor) -> TransitionChunk:
    while (chunk := actor.step()) is None:
        pass
    return chunk


def test_an_actor_cannot_speak_for_another_actor(tmp_path: Path) -> None:
    """Access control lets actor0 put on transitions/actor0 only; a chunk there that says it is
    actor1's, far ahead in actor1's stream, is a "key_mismatch" drop. Taken at its word, it went
    into the replay as actor1's data and made actor1's real chunks look like resends, dropped
    as duplicates."""
    cfg = smoke(tmp_path)
    run = cfg.run_id
    bus = InProcessBus()
    rogue = InProcessTransport(bus)
    actors = [Actor(cfg, 0), Actor(cfg, 1)]
    try:
        first = [first_chunk(a) for a in actors]
    finally:
        for a in actors:
            a.close()
    posing = dataclasses.replace(first[0], sender="actor1", seq=first[1].seq + 1000)
    loop = LearnerLoop(cfg, InProcessTransport(bus), resume=False)
    try:
        rogue.publish(keys.transitions_key(run, "actor0"), encode(posing))
        rogue.publish(keys.transitions_key(run, "actor1"), encode(first[1]))
        loop.tick()
    finally:
        loop.close()
    assert loop.counters.dropped == {"key_mismatch": 1}
    counts = loop.learner.counters
    assert counts.env_steps == first[1].steps and counts.duplicate_chunks == 0
    assert loop.learner.progress_message({}).received == {"actor1": first[1].position}
