"""A slow, lossy link between an actor and its learner (issue 35): 200 ms each way, 10 Mbit/s,
connections reset now and then (tests/fault_proxy.py, on loopback; this kernel has no netem).
The proxy itself is checked first: its faults are what it says."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
from cluster_helpers import EXE, QUICK, free_port, rows
from fault_proxy import FaultProxy
from netns_helpers import Procs

from mvd.checkpoint import load_latest


def echo_server() -> tuple[int, socket.socket]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()

    def serve() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            threading.Thread(target=echo, args=(conn,), daemon=True).start()

    def echo(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    return srv.getsockname()[1], srv


@pytest.mark.timeout(60)
def test_the_proxy_delays_caps_and_resets() -> None:
    port, srv = echo_server()
    slow = FaultProxy(free_port(), port, latency_s=0.2).start()
    capped = FaultProxy(free_port(), port, rate_bps=8e6).start()  # 1 MB/s each way
    flaky = FaultProxy(free_port(), port, reset_per_s=1.0).start()
    try:
        with socket.create_connection(("127.0.0.1", slow.listen_port), 5) as c:
            t0 = time.monotonic()
            c.sendall(b"ping")
            assert c.recv(16) == b"ping"
            assert time.monotonic() - t0 >= 0.4  # 200 ms there, 200 ms back
        with socket.create_connection(("127.0.0.1", capped.listen_port), 5) as c:
            blob = bytes(500_000)
            t0 = time.monotonic()
            c.sendall(blob)
            got = 0
            while got < len(blob):
                got += len(c.recv(65536))
            assert time.monotonic() - t0 >= 0.45  # 0.5 MB at 1 MB/s (both ways overlap)
        with socket.create_connection(("127.0.0.1", flaky.listen_port), 5) as c:
            c.settimeout(5)
            assert c.recv(16) == b""  # closed under it within a few seconds
        assert flaky.stats["resets"] == 1
    finally:
        for p in (slow, capped, flaky):
            p.stop()
        srv.close()


@pytest.mark.timeout(300)
def test_a_run_over_a_slow_lossy_link_finishes_with_weights_reaching_the_actor(
    procs: Procs, tmp_path: Path
) -> None:
    runs = tmp_path / "runs"
    run = runs / "lossy"
    common = ("--preset", "smoke", "--run", "lossy", "--runs-dir", str(runs))
    learner_port, proxy_port = free_port(), free_port()
    proxy = FaultProxy(
        proxy_port, learner_port, latency_s=0.2, rate_bps=10e6, reset_per_s=0.01, seed=3
    ).start()
    try:
        listen = f"tcp/127.0.0.1:{learner_port}"
        budget = ("--set", "total_steps=1500", "--listen", listen)
        learner = procs.start(
            "learner", [str(EXE), "learner", *common, *QUICK, *budget], cwd=tmp_path
        )
        connect = ("--connect", f"tcp/127.0.0.1:{proxy_port}")
        actor = procs.start("actor", [str(EXE), "actor", *common, *connect], cwd=tmp_path)
        assert learner.wait(240) == 0, procs.output(learner)[-3000:]
        assert actor.wait(60) == 0, procs.output(actor)[-3000:]
    finally:
        proxy.stop()
    last = rows(run / "progress.csv")[-1]
    assert int(last["acting_policy_version"]) > 1  # weights crossed the slow link
    _, final = load_latest(run / "checkpoints")  # type: ignore[misc]
    c = final["counters"]
    assert c["env_steps"] >= 1500 and c["seq_gaps"] == 0, c
    assert proxy.stats["bytes_down"] > 0 and proxy.stats["connections"] >= 1
    lag = [float(r["policy_lag_avg"]) for r in rows(run / "progress.csv") if r["policy_lag_avg"]]
    assert lag  # the lag is measured (BENCHMARKS.md has it against a clean link)
