"""`keys.wiring()` is what the roles do (issue 15): a learner, an actor and an evaluator run
their real loops (`run_learner`, `run_actor`, `run_evaluator`) over the in-process transport on
a smoke run; every put, subscription, queryable, query, liveliness token and watch each declares
is a row of `wiring()` that names the role, puts with the row's congestion control, and each
role publishes every put row that names it as a publisher."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from actors.worker import run_actor, run_evaluator
from learner.worker import run_learner
from mvd.config import apply_overrides, preset, train_cameras
from protocol import keys
from protocol.transport import Congestion, Handle, InProcessBus, InProcessTransport, Subscription

pytestmark = pytest.mark.timeout(240)


class Recording(InProcessTransport):
    """An in-process transport that records what its role declares, by wiring row."""

    def __init__(self, bus: InProcessBus, role: str) -> None:
        super().__init__(bus)
        self.role = role
        self.used: set[tuple[str, str, str]] = set()
        """(what: put/subscribe/queryable/query/token/watch, wire key, congestion or "-")."""
        self.unknown: list[tuple[str, str]] = []
        self.process_id = ""

    def _note(self, what: str, key: str, congestion: str = "-") -> None:
        if what in ("token", "watch"):
            self.used.add((what, key, "-"))
            return
        wire = keys.wire_for(key.replace("*", "x"))
        if wire is None:
            self.unknown.append((what, key))
        else:
            self.used.add((what, wire.key, congestion))

    def publish(self, key: str, payload: bytes, *, congestion: Congestion | None = None) -> None:
        self._note("put", key, congestion or keys.congestion_for(key))
        super().publish(key, payload, congestion=congestion)

    def subscribe(
        self, key_expr: str, *, maxsize: int = 1024, newest_wins: bool = False
    ) -> Subscription:
        self._note("subscribe", key_expr)
        return super().subscribe(key_expr, maxsize=maxsize, newest_wins=newest_wins)

    def declare_queryable(self, key: str, handler: Callable[[bytes], bytes | None]) -> Handle:
        self._note("queryable", key)
        return super().declare_queryable(key, handler)

    def get(self, key: str, payload: bytes = b"", *, timeout: float = 5.0) -> bytes | None:
        self._note("query", key)
        return super().get(key, payload, timeout=timeout)

    def declare_token(self, key: str) -> Handle:
        self._note("token", key)
        self.process_id = keys.parse_alive_key(key)[2]
        return super().declare_token(key)

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]) -> Handle:
        self._note("watch", key_expr)
        return super().watch_liveliness(key_expr, on_change)


def allowed(run: str, role: str) -> set[tuple[str, str, str]]:
    """What `wiring()` lets `role` do, in `Recording.used` terms."""
    out: set[tuple[str, str, str]] = set()
    for w in keys.wiring(run):
        if w.kind == "put":
            if role in w.publishers:
                out.add(("put", w.key, w.congestion))
            if role in w.subscribers:
                out.add(("subscribe", w.key, "-"))
        elif w.kind == "queryable":
            if role in w.publishers:
                out.add(("queryable", w.key, "-"))
            if role in w.subscribers:
                out.add(("query", w.key, "-"))
    return out


def test_each_role_declares_what_the_wiring_says(tmp_path: Path) -> None:
    cfg = apply_overrides(
        preset("smoke", run_id="wired", runs_dir=str(tmp_path)),
        {"total_steps": 300, "evaluator.eval_every": 150, "evaluator.eval_episodes": 1},
    )
    bus, stop = InProcessBus(), threading.Event()
    roles = {r: Recording(bus, r) for r in ("learner", "actor", "evaluator")}
    cams = train_cameras(cfg)[:1]
    threads = [
        threading.Thread(target=run_learner, args=(cfg, roles["learner"], stop)),
        threading.Thread(target=run_actor, args=(cfg, 0, roles["actor"], stop)),
        threading.Thread(target=run_evaluator, args=(cfg, cams, roles["evaluator"], stop)),
    ]
    for t in threads:
        t.start()
    threads[0].join(180)  # the learner ends at the budget; the others on its done progress
    stop.set()
    for t in threads:
        t.join(60)
    assert not any(t.is_alive() for t in threads)
    assert (tmp_path / "wired" / "eval.csv").is_file()  # the evaluator did evaluate
    for role, rec in roles.items():
        assert not rec.unknown, (role, rec.unknown)
        declared = {u for u in rec.used if u[0] not in ("token", "watch")}
        assert declared <= allowed("wired", role), (role, declared - allowed("wired", role))
        puts = {u for u in allowed("wired", role) if u[0] == "put"}
        assert puts <= declared, (role, puts - declared)  # every put row it is named for
        live = next(w for w in keys.wiring("wired") if w.kind == "liveliness")
        for what, key, _ in rec.used - declared:
            assert keys.key_intersects(live.subscribe, key), (role, what, key)
            assert role in (live.publishers if what == "token" else live.subscribers)
        assert ("token", keys.alive_key("wired", role, rec.process_id), "-") in rec.used
