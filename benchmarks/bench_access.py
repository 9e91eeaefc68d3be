"""The cost of per-role access control (protocol/access.py): session open time and put/receive
rate, with and without (usrpwd authentication + the ACL generated from `keys.wiring()`).

Run: .venv/bin/python benchmarks/bench_access.py [--opens 10] [--small 20000] [--big 1000]
     [--write]

1. Open time: the learner's router session (with the ACL it parses the rules) and an actor's
   client session (with it, the usrpwd challenge), median of `--opens` opens each.
2. Rate (median of `--repeats`): a spawned "actor" process (client, its own credentials) puts
   `--small` 1 KB and `--big` 200 KB payloads on its transitions key with
   CongestionControl.BLOCK; the router in this process receives them. Messages/s and MB/s
   from the first to the last received.
`--write` replaces the "## Access control (protocol/access.py)" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine, write_section  # noqa: E402
from protocol import ZenohSettings, ZenohTransport, keys  # noqa: E402
from protocol.access import (  # noqa: E402
    Principal,
    client_overrides,
    router_overrides,
    run_principals,
    write_credentials,
)

SECTION = "## Access control (protocol/access.py)"
RUN = "bench-acl"
ACTOR = Principal("actor", "actor0")


def _settings(ep: str, folder: Path | None, *, router: bool) -> ZenohSettings:
    if router:
        over = router_overrides(folder) if folder else ()
        return ZenohSettings(mode="router", listen=(ep,), overrides=over)
    over = client_overrides(folder, ACTOR) if folder else ()
    return ZenohSettings(mode="client", connect=(ep,), overrides=over)


def open_times(folder: Path | None, n: int) -> tuple[float, float]:
    """Median ms to open (router, client)."""
    router_ms, client_ms = [], []
    for _ in range(n):
        ep = f"tcp/127.0.0.1:{free_port()}"
        t0 = time.perf_counter()
        router = ZenohTransport(_settings(ep, folder, router=True))
        router_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        client = ZenohTransport(_settings(ep, folder, router=False))
        client_ms.append((time.perf_counter() - t0) * 1e3)
        client.close()
        router.close()
    return statistics.median(router_ms), statistics.median(client_ms)


def _actor(ep: str, folder: str | None, sizes: list[tuple[int, int]], ready: Any) -> None:
    t = ZenohTransport(_settings(ep, Path(folder) if folder else None, router=False))
    key = keys.transitions_key(RUN, ACTOR.process_id or "")
    t.wait_for_subscribers(key, 10.0)
    ready.wait(10.0)
    for n, size in sizes:
        payload = b"x" * size
        for _ in range(n):
            t.publish(key, payload, congestion="block")
    time.sleep(1.0)
    t.close()


def rate(folder: Path | None, n_small: int, n_big: int) -> dict[str, tuple[float, float]]:
    """{'1 KB': (msgs/s, MB/s), '200 KB': ...} received by the router from a spawned actor."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohTransport(_settings(ep, folder, router=True))
    sub = router.subscribe(keys.transitions_all_key(RUN), maxsize=1_000_000)
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    sizes = [(n_small, 1_000), (n_big, 200_000)]
    child = ctx.Process(target=_actor, args=(ep, str(folder) if folder else None, sizes, ready))
    child.start()
    out: dict[str, tuple[float, float]] = {}
    try:
        time.sleep(1.0)
        ready.set()
        want = {size: n for n, size in sizes}
        got = {size: 0 for size in want}
        first: dict[int, float] = {}
        last: dict[int, float] = {}
        deadline = time.monotonic() + 60
        while got != want and time.monotonic() < deadline:
            batch = sub.drain()
            if not batch:
                time.sleep(0.0005)
                continue
            now = time.perf_counter()
            for sample in batch:
                size = len(sample.payload)
                got[size] += 1
                first.setdefault(size, now)
                last[size] = now
        for n, size in sizes:
            secs = max(last.get(size, 0.0) - first.get(size, 0.0), 1e-9)
            label = f"{size // 1000} KB"
            out[label] = (n / secs, n * size / secs / 1e6) if got[size] == n else (0.0, 0.0)
    finally:
        child.join(30)
        if child.is_alive():
            child.kill()
            child.join(5)
        router.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--opens", type=int, default=10)
    ap.add_argument("--small", type=int, default=20000)
    ap.add_argument("--big", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3, help="rate runs per setting (median)")
    ap.add_argument("--write", action="store_true", help="write the BENCHMARKS.md section")
    args = ap.parse_args()
    folder = write_credentials(Path(tempfile.mkdtemp()) / "access", RUN, run_principals(4))
    rows = []
    for label, f in (("off (today's default)", None), ("on (usrpwd + ACL)", folder)):
        router_ms, client_ms = open_times(f, args.opens)
        runs = [rate(f, args.small, args.big) for _ in range(args.repeats)]
        r = {
            k: (statistics.median(x[k][0] for x in runs), statistics.median(x[k][1] for x in runs))
            for k in runs[0]
        }
        rows.append((label, router_ms, client_ms, r))
        rates = ", ".join(f"{k} {m:,.0f} msg/s {mb:.0f} MB/s" for k, (m, mb) in r.items())
        print(f"{label}: open router {router_ms:.1f} ms, client {client_ms:.1f} ms, {rates}")
    lines = [
        SECTION,
        "",
        "`.venv/bin/python benchmarks/bench_access.py --write`: the learner's router session and "
        "an actor's client session (separate process) on 127.0.0.1, without and with per-role "
        "access control (usrpwd + the ACL generated from `keys.wiring()` for 4 actors). Open: "
        f"median of {args.opens}; rate: {args.small} x 1 KB then {args.big} x 200 KB puts "
        f"(BLOCK) from the actor, received by the router, median of {args.repeats} runs. The "
        "router's open time is Zenoh's own start-up (~0.5 s either way); on this shared machine "
        "the rates vary up to 2x between runs, more than the difference between the rows.",
        "",
        "| access control | open router (ms) | open client (ms) | 1 KB msg/s | 200 KB msg/s "
        "(MB/s) |",
        "|---|---|---|---|---|",
    ]
    for label, router_ms, client_ms, r in rows:
        small, big = r["1 KB"], r["200 KB"]
        lines.append(
            f"| {label} | {router_ms:.1f} | {client_ms:.1f} | {small[0]:,.0f} | "
            f"{big[0]:,.0f} ({big[1]:.0f}) |"
        )
    lines += ["", f"Machine: {machine()}."]
    if args.write:
        write_section(ROOT / "BENCHMARKS.md", SECTION, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
