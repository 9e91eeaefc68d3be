"""Real Zenoh sessions on 127.0.0.1, other processes started with "spawn" (never fork a session).

Every test picks free ports, so the suite can run beside itself; every child is joined or
killed before the test returns, every session closed within its `close_timeout_s`.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
import zenoh
from protocol_helpers import (
    SPAWN,
    all_messages,
    child_get_latest,
    child_hold_token,
    child_publish_all,
    child_publish_heartbeats,
    child_rogue,
    free_port,
    listen_settings,
    make_weights,
    messages_equal,
    spawned,
    wait_until,
)

from protocol import (
    Heartbeat,
    ReceiveCounters,
    TransitionChunk,
    Weights,
    ZenohSettings,
    ZenohTransport,
    decode,
    encode,
    keys,
    receive,
    zenoh_config,
)
from protocol.messages import Message
from protocol.zenoh_transport import Mode

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def hub() -> Iterator[tuple[ZenohTransport, int]]:
    """A listening session in the test process (as the learner is); closed, bounded, after."""
    port = free_port()
    t = ZenohTransport(listen_settings(port))
    yield t, port
    t0 = time.perf_counter()
    t.close()
    assert time.perf_counter() - t0 < t.settings.close_timeout_s + 1


def run_id(name: str) -> str:
    return f"{name}-{os.getpid()}-{time.monotonic_ns() % 10**9}"


# ---- configs ---------------------------------------------------------------------------------


def setting(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))  # a JSON string; "null" where unset


def scouting_is_off(config: zenoh.Config) -> bool:
    """Explicitly false: unset means Zenoh's default, which is multicast *on*."""
    return (
        setting(config, "scouting/multicast/enabled") is False
        and setting(config, "scouting/gossip/enabled") is False
    )


def test_every_config_has_scouting_off(tmp_path: Path) -> None:
    loud = tmp_path / "loud.json5"
    loud.write_text(
        '{ mode: "router", // a file that asks for discovery\n'
        "  scouting: { multicast: { enabled: true }, gossip: { enabled: true } },\n"
        '  listen: { endpoints: ["tcp/127.0.0.1:0"] } }\n'
    )
    cases = [
        ZenohSettings(),
        ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:7447",)),
        ZenohSettings(
            mode="client", connect=("tcp/127.0.0.1:7447",), lease_ms=2000, reconnect_max_ms=8000
        ),
        ZenohSettings(mode="router", listen=("tcp/127.0.0.1:7448",)),
        ZenohSettings(config_file=str(loud)),
        ZenohSettings(config_file=str(loud), mode="peer", connect=("tcp/127.0.0.1:1",)),
    ]
    for s in cases:
        assert scouting_is_off(zenoh_config(s)), s
    c = zenoh_config(cases[2])
    assert setting(c, "mode") == "client" and setting(c, "transport/link/tx/lease") == 2000
    retry = setting(c, "connect/retry")
    assert isinstance(retry, dict) and retry["period_max_ms"] == 8000
    assert setting(zenoh_config(cases[4]), "mode") == "router"  # the file's own mode is kept
    # the project's shipped configs must say it themselves, not rely on zenoh_config
    shipped = sorted((REPO / "deploy" / "zenoh").glob("*.json5"))
    for path in shipped:
        assert scouting_is_off(zenoh.Config.from_file(str(path))), path
    print(f"checked {len(cases)} built configs and {len(shipped)} shipped json5 files")


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"mode": "server"}, "mode"),
        ({"listen": ("127.0.0.1:7447",)}, "endpoint"),
        ({"connect": ("carrier-pigeon/x",)}, "endpoint"),
        ({"mode": "client"}, "connect endpoints"),
        ({"config_file": "/nonexistent.json5"}, "does not exist"),
        ({"lease_ms": 5}, "lease_ms"),
        ({"reconnect_max_ms": 10}, "reconnect_max_ms"),
    ],
)
def test_settings_validation(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ZenohSettings(**kw)  # type: ignore[arg-type]


# ---- between processes -----------------------------------------------------------------------


def test_every_message_type_and_20mb_weights_cross_processes(
    hub: tuple[ZenohTransport, int],
) -> None:
    t, port = hub
    run = run_id("rt")
    sub = t.subscribe(f"mvd/{run}/**", maxsize=64)
    expected = all_messages(run, seed=3)
    big = make_weights(np.random.default_rng(3), run=run, nbytes=20 << 20)
    done, errors = SPAWN.Event(), SPAWN.Queue()
    counters = ReceiveCounters()
    got: list[object] = []
    with spawned(child_publish_all, port, run, 3, 20, done, errors):
        t0 = time.perf_counter()
        while len(got) < len(expected) + 1 and time.perf_counter() - t0 < 30:
            got += receive(sub, None, run, counters, expect=get_args(Message))  # every kind
            time.sleep(0.01)
        done.set()
    assert errors.empty(), errors.get()
    assert counters.dropped == {}, counters
    assert len(got) == len(expected) + 1
    for want, have in zip(expected, got, strict=False):
        assert messages_equal(want, have), type(want).__name__  # type: ignore[arg-type]
    last = got[-1]
    assert isinstance(last, Weights) and last.nbytes > 20e6
    assert last.checksum == big.checksum  # verified on decode too


def test_late_joiner_gets_latest_weights_from_the_queryable(
    hub: tuple[ZenohTransport, int],
) -> None:
    t, port = hub
    run = run_id("late")
    w = make_weights(np.random.default_rng(1), run=run, nbytes=2 << 20, version=42)
    latest = {"payload": encode(w)}
    t.serve_latest(keys.latest_weights_key(run), lambda: latest["payload"])
    results = SPAWN.Queue()
    with spawned(child_get_latest, port, run, results):
        version, checksum, seconds = results.get(timeout=30)
    print(f"late joiner got version {version} after {seconds * 1e3:.0f} ms")
    assert (version, checksum) == (42, w.checksum)


def test_sigkill_removes_the_liveliness_token(hub: tuple[ZenohTransport, int]) -> None:
    t, port = hub
    run = run_id("kill")
    alive: dict[str, bool] = {}
    gone = threading.Event()
    gone_at: list[float] = []

    def on_change(key: str, is_alive: bool) -> None:
        alive[key] = is_alive
        if not is_alive:
            gone_at.append(time.perf_counter())
            gone.set()

    t.watch_liveliness(keys.alive_all_key(run), on_change)
    ready = SPAWN.Event()
    key = keys.alive_key(run, "actor", "a0")
    with spawned(child_hold_token, port, run, ready, stop_after=5) as p:
        assert ready.wait(20)
        assert wait_until(lambda: alive.get(key) is True, 10)
        t0 = time.perf_counter()
        assert p.pid is not None
        os.kill(p.pid, signal.SIGKILL)
        assert gone.wait(5), "token still alive 5 s after SIGKILL"
    took = gone_at[0] - t0
    print(f"liveliness token gone {took * 1e3:.1f} ms after SIGKILL")
    assert alive[key] is False and took < 3.0


def test_slow_consumer_drops_oldest_and_counts(hub: tuple[ZenohTransport, int]) -> None:
    t, port = hub
    run = run_id("slow")
    n, maxsize = 200, 16
    sub = t.subscribe(keys.heartbeat_all_key(run), maxsize=maxsize)
    done = SPAWN.Event()
    with spawned(child_publish_heartbeats, port, run, n, done):
        arrived = wait_until(lambda: sub.received >= n, 30)  # consumer too slow: never drains
        done.set()
    assert arrived, sub.received
    counters = ReceiveCounters()
    out = receive(sub, None, run, counters, expect=Heartbeat)
    assert [m.seq for m in out] == list(range(n - maxsize, n))  # the newest survive
    assert sub.dropped_overflow == n - maxsize
    assert counters.dropped == {"overflow": n - maxsize}


def test_rogue_publisher_garbage_is_counted_and_good_chunks_still_arrive(
    hub: tuple[ZenohTransport, int],
) -> None:
    t, port = hub
    run = run_id("rogue")
    n_good = 14
    sub = t.subscribe(keys.transitions_all_key(run), maxsize=1000)
    done = SPAWN.Event()
    counters = ReceiveCounters()
    good: list[object] = []
    with spawned(child_rogue, port, run, n_good, done):
        t0 = time.perf_counter()
        while len(good) < n_good and time.perf_counter() - t0 < 30:
            good += receive(sub, None, run, counters, expect=TransitionChunk)
            time.sleep(0.01)
        done.set()
    assert [m.seq for m in good] == list(range(n_good))  # type: ignore[attr-defined]
    assert counters.received == 2 * n_good
    assert counters.dropped == {"malformed": n_good - 2, "foreign_run": 2}


def test_publish_to_nobody_and_get_without_queryable_return_quickly(
    hub: tuple[ZenohTransport, int],
) -> None:
    t, _ = hub
    run = run_id("empty")
    t.publish(keys.progress_key(run), b"x", congestion="drop")
    t0 = time.perf_counter()
    assert t.get(keys.latest_weights_key(run), timeout=2.0) is None
    assert time.perf_counter() - t0 < 2.5
    assert t.wait_for_subscribers(keys.weights_key(run), 0.05) is False
    # one session sees its own puts (as Zenoh delivers locally), through the same queue
    sub = t.subscribe(keys.weights_key(run))
    w = make_weights(np.random.default_rng(0), run=run)
    t.publish(keys.weights_key(run), encode(w))
    s = sub.get(timeout=5)
    assert s is not None and messages_equal(decode(s.payload), w)


def test_topology_router_hub_forwards_but_a_peer_hub_does_not() -> None:
    """With scouting off, only a router hub relays between the processes connected to it.

    This pins the trap documented in `protocol.zenoh_transport`: in a peer star (everyone
    connects to the learner), a supervisor connected to the learner sees neither the actors'
    puts nor their liveliness tokens. A `mode="router"` hub with clients around it does.
    """
    run = run_id("topo")
    key, token_key = keys.heartbeat_key(run, "actor", "b"), keys.alive_key(run, "actor", "b")
    topologies: tuple[tuple[Mode, Mode, bool], ...] = (
        ("router", "client", True),
        ("peer", "peer", False),
    )
    for hub_mode, member_mode, relays in topologies:
        port = free_port()
        hub = ZenohTransport(ZenohSettings(mode=hub_mode, listen=(f"tcp/127.0.0.1:{port}",)))
        members = [
            ZenohTransport(ZenohSettings(mode=member_mode, connect=(f"tcp/127.0.0.1:{port}",)))
            for _ in range(2)
        ]
        try:
            b, c = members
            sub = c.subscribe(keys.heartbeat_all_key(run))
            seen: dict[str, bool] = {}
            c.watch_liveliness(keys.alive_all_key(run), seen.__setitem__)
            b.declare_token(token_key)
            hub_sub = hub.subscribe(keys.heartbeat_all_key(run))
            assert b.wait_for_subscribers(key, 10)  # the hub's subscription, at least
            time.sleep(0.3)  # let c's declarations propagate where they will
            b.publish(key, b"hb")
            assert hub_sub.get(timeout=5) is not None
            got = sub.get(timeout=1.0)
            assert (got is not None) is relays, f"{hub_mode} hub, {member_mode}s"
            assert (seen.get(token_key) is True) is relays, f"{hub_mode} hub, {member_mode}s"
        finally:
            for t in (*members, hub):
                t.close()


def test_open_errors_are_clear(hub: tuple[ZenohTransport, int]) -> None:
    _, port = hub
    with pytest.raises(RuntimeError, match="cannot open a zenoh peer session"):
        ZenohTransport(listen_settings(port))  # the port is the hub's
    with pytest.raises(RuntimeError, match="client"):
        ZenohTransport(ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",)))
