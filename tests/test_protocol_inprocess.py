"""The bounded subscription queue, the in-process transport and `receive()`."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np
import pytest
from protocol_helpers import all_messages, make_chunk, messages_equal

from protocol import (
    Heartbeat,
    InProcessBus,
    InProcessTransport,
    ReceiveCounters,
    Sample,
    Subscription,
    TransitionChunk,
    Weights,
    decode,
    encode,
    keys,
    receive,
)

pytestmark = pytest.mark.timeout(30)
RUN = "r1"


def test_subscription_drops_oldest_on_overflow() -> None:
    sub = Subscription("a/b", maxsize=3)
    for i in range(10):
        sub.push(Sample("a/b", bytes([i])))
    assert (sub.received, sub.dropped_overflow, len(sub)) == (10, 7, 3)
    assert [s.payload[0] for s in sub.drain()] == [7, 8, 9]
    assert sub.drain() == [] and sub.get() is None


def test_subscription_get_waits_and_close_wakes() -> None:
    sub = Subscription("k", maxsize=4)
    t0 = time.perf_counter()
    assert sub.get(timeout=0.05) is None
    assert time.perf_counter() - t0 >= 0.04
    threading.Timer(0.05, lambda: sub.push(Sample("k", b"x"))).start()
    got = sub.get(timeout=2.0)
    assert got is not None and got.payload == b"x"
    threading.Timer(0.05, sub.close).start()
    t0 = time.perf_counter()
    assert sub.get(timeout=5.0) is None
    assert time.perf_counter() - t0 < 1.0
    sub.push(Sample("k", b"late"))  # ignored after close
    assert sub.received == 1
    sub.drain(max_items=0)
    with pytest.raises(ValueError):
        Subscription("k", maxsize=0)


def test_pub_sub_with_wildcards() -> None:
    bus = InProcessBus()
    learner, actor = InProcessTransport(bus), InProcessTransport(bus)
    every = learner.subscribe(keys.transitions_all_key(RUN))
    everything = learner.subscribe(f"mvd/{RUN}/**")
    weights = actor.subscribe(keys.weights_key(RUN))
    chunk = make_chunk(np.random.default_rng(0), run=RUN)
    actor.publish(keys.transitions_key(RUN, "a0"), encode(chunk))
    actor.publish(keys.transitions_key(RUN, "a1"), encode(chunk))
    actor.publish(keys.transitions_key("other", "a0"), encode(chunk))
    learner.publish(keys.latest_weights_key(RUN), b"not for weights subscribers")
    assert [s.key for s in every.drain()] == [
        keys.transitions_key(RUN, "a0"),
        keys.transitions_key(RUN, "a1"),
    ]
    assert len(everything.drain()) == 3
    assert weights.drain() == []
    with pytest.raises(ValueError):
        actor.publish("mvd/r1/bad key", b"")
    learner.close()
    actor.publish(keys.transitions_key(RUN, "a0"), b"x")
    assert every.drain() == [] and every.closed
    with pytest.raises(RuntimeError, match="closed"):
        learner.publish("a", b"")
    actor.close()


def test_queryable_serve_latest_and_get() -> None:
    bus = InProcessBus()
    server, client = InProcessTransport(bus), InProcessTransport(bus)
    key = keys.latest_weights_key(RUN)
    assert client.get(key, timeout=0.1) is None
    latest = {"payload": b""}
    handle = server.serve_latest(key, lambda: latest["payload"] or None)
    assert client.get(key) is None  # nothing published yet: no reply
    w = next(m for m in all_messages(RUN) if isinstance(m, Weights))
    latest["payload"] = encode(w)
    got = client.get(key)
    assert got is not None and messages_equal(decode(got), w)
    echo = server.declare_queryable(keys.policy_act_key(RUN), lambda req: b"echo:" + req)
    assert client.get(keys.policy_act_key(RUN), b"hi") == b"echo:hi"

    def boom(req: bytes) -> bytes:
        raise RuntimeError("handler bug")

    server.declare_queryable("mvd/r1/boom", boom)
    assert client.get("mvd/r1/boom") is None  # logged, no reply, no crash
    handle.close()
    echo.close()
    assert client.get(key) is None
    server.close()
    client.close()


def test_liveliness_history_and_changes() -> None:
    bus = InProcessBus()
    sup, actor = InProcessTransport(bus), InProcessTransport(bus)
    events: list[tuple[str, bool]] = []
    early = actor.declare_token(keys.alive_key(RUN, "actor", "a0"))
    watch = sup.watch_liveliness(keys.alive_all_key(RUN), lambda k, a: events.append((k, a)))
    assert events == [(keys.alive_key(RUN, "actor", "a0"), True)]  # history
    actor.declare_token(keys.alive_key(RUN, "actor", "a1"))
    actor.declare_token(keys.alive_key("other", "actor", "a1"))  # another run: not watched
    early.close()
    early.close()  # idempotent
    actor.close()  # its remaining tokens go with it
    assert events[1:] == [
        (keys.alive_key(RUN, "actor", "a1"), True),
        (keys.alive_key(RUN, "actor", "a0"), False),
        (keys.alive_key(RUN, "actor", "a1"), False),
    ]
    watch.close()
    assert sup.wait_for_subscribers("x", 0.01) is False
    sup.subscribe("x")
    assert sup.wait_for_subscribers("x", 0.01) is True
    sup.close()


def test_receive_counts_and_drops_with_one_log_line_per_reason(
    caplog: pytest.LogCaptureFixture,
) -> None:
    t = InProcessTransport()
    sub = t.subscribe(keys.transitions_all_key(RUN), maxsize=50)
    key = keys.transitions_key(RUN, "x")
    rng = np.random.default_rng(0)
    good = [
        make_chunk(rng, run=RUN, sender="x", seq=i, T=2, first_step=2 + 2 * i) for i in range(5)
    ]
    hb = Heartbeat(run_id=RUN, sender="x", seq=0, role="actor", process_id="x", pid=1, status="ok")
    for g in good:
        t.publish(key, b"garbage")
        t.publish(key, b"more garbage")
        t.publish(key, encode(make_chunk(rng, run="foreign", sender="x", T=2, first_step=2)))
        t.publish(key, encode(hb))
        t.publish(key, encode(dataclasses.replace(g, sender="y")))  # x saying it is y
        t.publish(key, encode(g))
    counters = ReceiveCounters()
    with caplog.at_level(logging.WARNING, logger="protocol.receive"):
        out = receive(sub, None, RUN, counters, expect=TransitionChunk)
    assert [m.seq for m in out] == [0, 1, 2, 3, 4]
    assert counters.received == 30 and counters.decoded == 5
    assert counters.dropped == {
        "malformed": 10,
        "foreign_run": 5,
        "wrong_type": 5,
        "key_mismatch": 5,
    }
    # one line per reason, not one per message (other loggers: a thread another test left)
    assert len([r for r in caplog.records if r.name == "protocol.receive"]) == 4
    # overflow is counted too
    for _ in range(60):
        t.publish(key, encode(good[0]))
    assert len(receive(sub, None, RUN, counters, expect=TransitionChunk, max_items=10)) == 10
    assert counters.dropped["overflow"] == 10
    assert len(receive(sub, None, RUN, counters, expect=TransitionChunk)) == 40
    assert counters.as_dict()["dropped_overflow"] == 10
    t.close()


def test_a_newest_wins_subscription_counts_what_newer_samples_replaced_apart_from_drops(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # an evaluator busy for minutes while weights keep coming loads the newest; the ones in
    # between are superseded, not lost: no drop counted, no warning logged
    t = InProcessTransport()
    key = keys.transitions_key(RUN, "actor-0")  # make_chunk's sender
    sub = t.subscribe(key, maxsize=4, newest_wins=True)
    plain = t.subscribe(key, maxsize=4)
    rng = np.random.default_rng(0)
    sent = [make_chunk(rng, run=RUN, seq=k, T=2, H=8, W=8) for k in range(10)]
    for m in sent:
        t.publish(key, encode(m))
    counters, plain_counters = ReceiveCounters(), ReceiveCounters()
    with caplog.at_level(logging.WARNING, logger="protocol.receive"):
        got = receive(sub, None, RUN, counters, expect=TransitionChunk)
    assert [m.seq for m in got] == [6, 7, 8, 9]
    assert counters.superseded == 6 and counters.dropped == {}
    assert not [r for r in caplog.records if r.name == "protocol.receive"]
    assert counters.as_dict()["superseded"] == 6
    assert (
        len(receive(plain, None, RUN, plain_counters, expect=TransitionChunk)) == 4
    )  # the same queue, counted as lost
    assert plain_counters.dropped == {"overflow": 6} and plain_counters.superseded == 0
    t.publish(key, encode(sent[0]))
    receive(sub, None, RUN, counters, expect=TransitionChunk)
    assert counters.superseded == 6  # counted once
    t.close()


def test_heartbeats_hold_the_token_and_are_rate_limited() -> None:
    from protocol.heartbeat import Heartbeats

    t = InProcessTransport()
    sub = t.subscribe(keys.heartbeat_all_key(RUN))
    beats = Heartbeats(t, RUN, "actor", "actor0", every_s=60.0)
    alive = keys.alive_key(RUN, "actor", "actor0")
    assert t.bus.tokens[alive] == 1  # declared at once, before any beat
    beats.beat("running", {"env_steps": 1})
    beats.beat("running", {"env_steps": 2})  # within every_s: not sent
    beats.beat("stopped", {"env_steps": 3}, force=True)  # the last one always goes
    got = [decode(s.payload) for s in sub.drain()]
    assert [(m.seq, m.status, m.counters["env_steps"]) for m in got] == [  # type: ignore[union-attr]
        (1, "running", 1),
        (2, "stopped", 3),
    ]
    assert all(isinstance(m, Heartbeat) and m.process_id == "actor0" for m in got)
    beats.close()
    assert t.bus.tokens[alive] == 0
    t.close()
