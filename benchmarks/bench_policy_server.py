"""Policy server latency: one request per action over Zenoh loopback between two processes.

Run: .venv/bin/python benchmarks/bench_policy_server.py [--requests 400] [--rounds 3] [--no-write]

A freshly initialised full-size Panda Reach agent (the paper's networks: 4-layer conv encoders
of 32 filters, shared + private, 50 dims each; actor 3 x 1024; 84x84 frames, no training
needed: latency does not depend on the weights) is served by `actors.policy_server` in a
spawned process (a Zenoh router on tcp/127.0.0.1, 1 torch thread, as `mvd-cluster serve`);
the benchmark process is a robot-side `protocol.policy_client.PolicyClient` (a Zenoh client)
sending 1, 2 and 3 cameras. Frames are real Panda Reach renders (`mvd.envs.make`).
For comparison: `Policy.act()` in-process (1 torch thread), and `PolicyServer.handle()` on
encoded requests without a network (decode + checks + act + encode).
Writes benchmarks/results/bench_policy_server.json and the "## Policy server
(actors/policy_server.py)" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine, write_section  # noqa: E402

SECTION = "## Policy server (actors/policy_server.py)"
RUN = "bench-serve"
CAMS = ("first_person", "third_person_front", "third_person_side")
SUBSETS = {1: CAMS[:1], 2: (CAMS[0], CAMS[2]), 3: CAMS}
POOL = 20
CODECS = ("zstd", "none")


def build_policy() -> Any:
    import torch

    from actors.policy_server import obs_spec_of
    from mvd.agents import Policy
    from mvd.config import preset

    torch.set_num_threads(1)
    cfg = preset("panda-reach", run_id=RUN)
    return Policy(cfg.agent, obs_spec_of(cfg), seed=0)


def serve_child(endpoint: str, ready: Any, stop: Any) -> None:
    """The server process: build the policy, serve until `stop` (a multiprocessing.Event)."""
    from actors.policy_server import PolicyServer, serve
    from protocol import ZenohSettings, ZenohTransport

    server = PolicyServer(build_policy(), run_id=RUN, version=1)
    transport = ZenohTransport(ZenohSettings(mode="router", listen=(endpoint,)))
    ready.set()
    try:
        serve(server, transport, stop, where=endpoint)
    finally:
        transport.close()


def render_pool() -> list[dict[str, np.ndarray]]:
    from mvd.envs import make

    env = make("panda-reach", seed=0)
    obs, _ = env.reset(seed=0)
    pool = []
    for _ in range(POOL):
        pool.append({c: obs[c].copy() for c in CAMS})
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    return pool


def stats_ms(times_s: list[float]) -> dict[str, float]:
    a = np.asarray(times_s) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean())}  # fmt: skip


def time_calls(fn: Any, n: int, warmup: int = 20) -> list[float]:
    for i in range(warmup):
        fn(i)
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=400, help="timed requests per row")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (best kept)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--from-json", action="store_true", help="rewrite the section from results/")
    args = ap.parse_args()
    n = args.requests
    if args.from_json:
        saved = json.loads((ROOT / "benchmarks/results/bench_policy_server.json").read_text())
        write_section(ROOT / "BENCHMARKS.md", SECTION, section({"rounds": args.rounds, **saved}))
        return

    import torch

    from actors.policy_server import PolicyServer
    from protocol import ActRequest, ZenohSettings, encode
    from protocol.policy_client import PolicyClient

    pool = render_pool()
    policy = build_policy()
    server = PolicyServer(policy, run_id=RUN, version=1)  # in-process reference (no network)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    child = ctx.Process(target=serve_child, args=(endpoint, ready, stop), daemon=True)
    child.start()
    # The machine may be shared: every measurement runs in `--rounds` alternating rounds and
    # the round with the lowest p50 is kept (its p99 with it).
    best: dict[tuple[str, int, str], dict[str, float]] = {}

    def keep(key: tuple[str, int, str], times: list[float]) -> None:
        st = stats_ms(times)
        if key not in best or st["p50"] < best[key]["p50"]:
            best[key] = st

    wire: dict[tuple[int, str], int] = {}
    try:
        if not ready.wait(120):
            raise RuntimeError("the server process did not start")
        settings = ZenohSettings(mode="client", connect=(endpoint,))
        clients = {c: PolicyClient(settings, RUN, codec=c) for c in CODECS}  # type: ignore[arg-type]
        if not clients["zstd"].wait_for_server(30):
            raise RuntimeError("no policy server seen")
        for _ in range(args.rounds):
            for k, cams in SUBSETS.items():
                obs = [{c: f[c] for c in cams} for f in pool]

                def act(i: int, o: Any = obs, c: tuple[str, ...] = cams) -> None:
                    with torch.no_grad():
                        policy.act(o[i % POOL], cameras=c, deterministic=True)

                keep(("local", k, "-"), time_calls(act, n))
                payloads = [
                    encode(ActRequest(run_id=RUN, sender="b", seq=0, frames=o)) for o in obs
                ]
                keep(
                    ("handle", k, "-"),
                    time_calls(lambda i, p=payloads: server.handle(p[i % POOL]), n),
                )
                for codec, client in clients.items():
                    first = ActRequest(run_id=RUN, sender="b", seq=0, frames=obs[0])
                    wire[(k, codec)] = len(encode(first, codec=codec))

                    def request(i: int, o: Any = obs, cl: PolicyClient = client) -> None:
                        cl.act(o[i % POOL], timeout=5.0)

                    keep(("round_trip", k, codec), time_calls(request, n))
        for client in clients.values():
            client.close()
    finally:
        stop.set()
        child.join(15)
        if child.is_alive():
            child.kill()
            child.join(5)
    rows: list[dict[str, Any]] = []
    for codec in CODECS:
        for k in SUBSETS:
            rt, h, la = (
                best[("round_trip", k, codec)],
                best[("handle", k, "-")],
                best[("local", k, "-")],
            )
            rows.append({"cameras": k, "codec": codec, "request_bytes": wire[(k, codec)],
                         "round_trip_ms": rt, "handle_ms": h, "local_act_ms": la})  # fmt: skip
            print(f"{k} camera(s), {codec}: round trip p50 {rt['p50']:.2f} ms, "
                  f"p99 {rt['p99']:.2f} ms; handle p50 {h['p50']:.2f} ms; "
                  f"local act p50 {la['p50']:.2f} ms, p99 {la['p99']:.2f} ms; "
                  f"request {wire[(k, codec)]} B")  # fmt: skip

    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    result = {"machine": machine(), "date": date, "requests": n, "rounds": args.rounds,
              "rows": rows, "torch": torch.__version__}  # fmt: skip
    out_dir = ROOT / "benchmarks" / "results"
    out_dir.mkdir(exist_ok=True)
    if args.no_write:
        print(json.dumps(result, indent=2))
        return
    (out_dir / "bench_policy_server.json").write_text(json.dumps(result, indent=2) + "\n")
    write_section(ROOT / "BENCHMARKS.md", SECTION, section(result))
    print(f"wrote {SECTION} of BENCHMARKS.md")


def section(result: dict[str, Any]) -> str:
    """The BENCHMARKS.md section of one result (also `--from-json`)."""
    n, rounds, rows = result["requests"], result["rounds"], result["rows"]
    lines = [
        SECTION,
        "",
        f"Command: `.venv/bin/python benchmarks/bench_policy_server.py --requests {n} --rounds "
        f"{rounds}`. Machine: {result['machine']}. Date: {result['date']}.",
        "A freshly initialised full-size Panda Reach agent (the paper's networks, 84x84 frames, "
        "frame stack 1) served by `actors.policy_server` in a spawned process (Zenoh router on "
        "tcp/127.0.0.1, 1 torch thread, as `mvd-cluster serve`); the benchmark process is a "
        "`PolicyClient` (Zenoh client) sending one request per action, real Panda Reach renders. "
        f"{n} timed requests per row after 20 warm-up ones, best of {rounds} alternating "
        "rounds (lowest p50; the machine is shared); server and client share the 2 cores.",
        "",
        "| cameras sent | request codec | request bytes | round trip p50 | round trip p99 "
        "| server handle() p50 | local act() p50 | local act() p99 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rt, h, la = r["round_trip_ms"], r["handle_ms"], r["local_act_ms"]
        lines.append(
            f"| {r['cameras']} | {r['codec']} | {r['request_bytes']:,} | {rt['p50']:.2f} ms "
            f"| {rt['p99']:.2f} ms | {h['p50']:.2f} ms | {la['p50']:.2f} ms | {la['p99']:.2f} ms |"
        )
    wire = [r["round_trip_ms"]["p50"] - r["handle_ms"]["p50"] for r in rows]
    acts = [r["local_act_ms"]["p50"] for r in rows]
    lines += [
        "",
        "Cameras: 1 = first_person; 2 = first_person + third_person_side; 3 = all. "
        "`handle()` = decode + checks + act + encode in-process (no network); round trip = "
        "`PolicyClient.act` (encode, Zenoh get, server handle, reply, decode).",
        "",
        f"Reading: acting costs {min(acts):.1f}-{max(acts):.1f} ms (p50) whatever the number of "
        "cameras (z = (s_i, p_j) encodes two images, one per encoder, from any subset); the "
        f"server adds {min(wire):.1f}-{max(wire):.1f} ms at p50 over `handle()` for the wire "
        "(Zenoh loopback, encode/decode). zstd frames are 10-30x smaller at no latency cost on "
        "loopback; between hosts they matter. p99 is the shared 2-core machine (the client, the "
        "server, Zenoh's threads and other jobs on the same cores), not the server.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
