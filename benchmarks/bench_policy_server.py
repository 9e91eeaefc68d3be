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

`--follow` (only these rows; the others are kept from the JSON): latency while weights arrive, as
`mvd-cluster serve --follow`. A stand-in learner process (a Zenoh router, as the learner's
session) publishes full-size Panda Reach `Weights` (20.5 MB, a new version each time) every
`--weights-every-s` s and serves the latest on its queryable; the server process follows it
with `WeightsFollower` on a client session and serves robots on its own router. The client
sends 3-camera zstd requests in alternating rounds with the broadcasts paused ("quiet") and
running ("weights arriving").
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
from protocol.codec import Codec  # noqa: E402

SECTION = "## Policy server (actors/policy_server.py)"
RUN = "bench-serve"
CAMS = ("first_person", "third_person_front", "third_person_side")
SUBSETS = {1: CAMS[:1], 2: (CAMS[0], CAMS[2]), 3: CAMS}
POOL = 20
CODECS: tuple[Codec, ...] = ("zstd", "none")


def build_policy() -> Any:
    import torch

    from mvd.agents import Policy
    from mvd.config import preset
    from mvd.envs import obs_spec_of

    torch.set_num_threads(1)
    cfg = preset("panda-reach", run_id=RUN)
    return Policy(cfg.agent, obs_spec_of(cfg.env), seed=0)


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


def publish_child(endpoint: str, ready: Any, publishing: Any, stop: Any, every_s: float) -> None:
    """The stand-in learner: Panda-size weights, a new version every `every_s` s while
    `publishing` is set; the newest also on the latest-weights queryable."""
    from protocol import ZenohSettings, ZenohTransport, encode, keys
    from protocol.messages import Weights

    tensors = {k: v.numpy().copy() for k, v in build_policy().tensors().items()}
    first = next(iter(tensors))
    transport = ZenohTransport(ZenohSettings(mode="router", listen=(endpoint,)))

    def message(version: int) -> bytes:
        tensors[first] += 1e-3  # new values: each broadcast is a different set (checksum)
        return encode(
            Weights(
                run_id=RUN, sender="learner", seq=version, policy_version=version, tensors=tensors
            )
        )

    latest = {"payload": message(1)}
    transport.serve_latest(keys.latest_weights_key(RUN), lambda: latest["payload"])
    ready.set()
    version = 1
    try:
        while not stop.wait(every_s):
            if publishing.is_set():
                version += 1
                latest["payload"] = message(version)
                transport.publish(keys.weights_key(RUN), latest["payload"])
    finally:
        transport.close()


def follow_child(endpoint: str, learner: str, ready: Any, stop: Any) -> None:
    """The server process of `mvd-cluster serve --follow`: serves robots on `endpoint`, follows
    the stand-in learner at `learner` (a client session, as the CLI opens)."""
    from actors.policy_server import PolicyServer, WeightsFollower, serve
    from mvd.config import preset
    from protocol import ZenohSettings, ZenohTransport

    server = PolicyServer(build_policy(), run_id=RUN, version=0)
    transport = ZenohTransport(ZenohSettings(mode="router", listen=(endpoint,)))
    run_transport = ZenohTransport(ZenohSettings(mode="client", connect=(learner,)))
    follower = WeightsFollower(server, run_transport, preset("panda-reach", run_id=RUN))
    ready.set()
    try:
        serve(server, transport, stop, where=endpoint, follower=follower)
    finally:
        transport.close()
        run_transport.close()


def bench_follow(args: argparse.Namespace) -> dict[str, Any]:
    """Round trips of 3-camera zstd requests, quiet vs while weights arrive (see the docstring)."""
    import torch

    from actors.policy_server import PolicyServer
    from mvd.agents import Policy
    from protocol import ZenohSettings
    from protocol.policy_client import PolicyClient

    pool = render_pool()
    # swap-in cost in-process: load 20.5 MB into the spare networks (what the follower thread
    # does beside the requests), 1 torch thread as the server
    server = PolicyServer(build_policy(), run_id=RUN, version=0)
    other: Policy = build_policy()
    tensors = {k: v.numpy().copy() for k, v in other.tensors().items()}
    server.load_weights(tensors, 1)  # the first load also builds the spare networks
    loads = []
    for v in range(2, 12):
        t0 = time.perf_counter()
        server.load_weights(tensors, v)
        loads.append(time.perf_counter() - t0)
    nbytes = sum(int(t.nbytes) for t in tensors.values())
    learner_ep, serve_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    pub_ready, srv_ready, publishing, stop = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Event()
    pub_args = (learner_ep, pub_ready, publishing, stop, args.weights_every_s)
    pub = ctx.Process(target=publish_child, args=pub_args, daemon=True)
    pub.start()
    if not pub_ready.wait(120):
        raise RuntimeError("the stand-in learner did not start")
    srv_args = (serve_ep, learner_ep, srv_ready, stop)
    srv = ctx.Process(target=follow_child, args=srv_args, daemon=True)
    srv.start()
    best: dict[str, dict[str, Any]] = {}
    try:
        if not srv_ready.wait(120):
            raise RuntimeError("the server process did not start")
        client = PolicyClient(ZenohSettings(mode="client", connect=(serve_ep,)), RUN)
        if not client.wait_for_server(30):
            raise RuntimeError("no policy server seen")
        obs = [{c: f[c] for c in CAMS} for f in pool]
        deadline = time.monotonic() + 60
        while client.act(obs[0], timeout=5.0).policy_version < 1:  # the latest weights
            if time.monotonic() > deadline:
                raise RuntimeError("the server never loaded the latest weights")
            time.sleep(0.1)
        for _ in range(args.rounds):
            for phase in ("quiet", "weights arriving"):
                if phase == "quiet":
                    publishing.clear()
                    time.sleep(args.weights_every_s + 0.5)  # a broadcast in flight lands first
                else:
                    publishing.set()
                versions: list[int] = []

                def request(i: int, out: list[int] = versions) -> None:
                    out.append(client.act(obs[i % POOL], timeout=10.0).policy_version)

                t0 = time.monotonic()
                times = time_calls(request, args.follow_requests)
                wall = time.monotonic() - t0
                st = {
                    **stats_ms(times),
                    "max": float(np.max(times) * 1e3),
                    "wall_s": wall,
                    "versions": sorted(set(versions[-args.follow_requests :])),
                    "requests": args.follow_requests,
                }
                if phase not in best or st["p50"] < best[phase]["p50"]:
                    best[phase] = st
                print(
                    f"{phase}: p50 {st['p50']:.2f} ms, p99 {st['p99']:.2f} ms, max "
                    f"{st['max']:.1f} ms over {wall:.1f} s; versions {st['versions'][0]}.."
                    f"{st['versions'][-1]} ({len(st['versions'])})"
                )
        client.close()
    finally:
        stop.set()
        for child in (srv, pub):
            child.join(15)
            if child.is_alive():
                child.kill()
                child.join(5)
    return {
        "weights_bytes": nbytes,
        "weights_every_s": args.weights_every_s,
        "load_ms": stats_ms(loads),
        "phases": best,
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": machine(),
        "rounds": args.rounds,
    }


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
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
    }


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
    ap.add_argument(
        "--follow",
        action="store_true",
        help="only the rows of a server following a run (kept with the others)",
    )
    ap.add_argument(
        "--follow-requests",
        type=int,
        default=2000,
        help="timed requests per --follow phase and round",
    )
    ap.add_argument(
        "--weights-every-s",
        type=float,
        default=1.0,
        help="--follow: seconds between the stand-in learner's broadcasts",
    )
    args = ap.parse_args()
    n = args.requests
    saved_json = ROOT / "benchmarks/results/bench_policy_server.json"
    if args.from_json:
        saved = json.loads(saved_json.read_text())
        write_section(ROOT / "BENCHMARKS.md", SECTION, section({"rounds": args.rounds, **saved}))
        return
    if args.follow:
        follow = bench_follow(args)
        if args.no_write:
            print(json.dumps(follow, indent=2))
            return
        # "rounds" of the main table: older JSON lacks it (they were measured with 3)
        saved = {"rounds": 3, **json.loads(saved_json.read_text()), "follow": follow}
        saved_json.write_text(json.dumps(saved, indent=2) + "\n")
        write_section(ROOT / "BENCHMARKS.md", SECTION, section(saved))
        print(f"wrote the follow rows of {SECTION} of BENCHMARKS.md")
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
        clients = {c: PolicyClient(settings, RUN, codec=c) for c in CODECS}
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
            rows.append(
                {
                    "cameras": k,
                    "codec": codec,
                    "request_bytes": wire[(k, codec)],
                    "round_trip_ms": rt,
                    "handle_ms": h,
                    "local_act_ms": la,
                }
            )
            print(
                f"{k} camera(s), {codec}: round trip p50 {rt['p50']:.2f} ms, "
                f"p99 {rt['p99']:.2f} ms; handle p50 {h['p50']:.2f} ms; "
                f"local act p50 {la['p50']:.2f} ms, p99 {la['p99']:.2f} ms; "
                f"request {wire[(k, codec)]} B"
            )

    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    result = {
        "machine": machine(),
        "date": date,
        "requests": n,
        "rounds": args.rounds,
        "rows": rows,
        "torch": torch.__version__,
    }
    if saved_json.exists() and "follow" in json.loads(saved_json.read_text()):
        result["follow"] = json.loads(saved_json.read_text())["follow"]  # measured on its own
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
    if "follow" in result:
        lines += follow_lines(result["follow"])
    return "\n".join(lines) + "\n"


def follow_lines(f: dict[str, Any]) -> list[str]:
    """The `serve --follow` rows: latency while weights arrive."""
    mb, every = f["weights_bytes"] / 1e6, f["weights_every_s"]
    lines = [
        "",
        "### While weights arrive (`mvd-cluster serve --follow`)",
        "",
        f"Command: `.venv/bin/python benchmarks/bench_policy_server.py --follow "
        f"--follow-requests {f['phases']['quiet']['requests']} --rounds {f['rounds']} "
        f"--weights-every-s {every:g}`. Machine: {f['machine']}. Date: {f['date']}.",
        f"A stand-in learner process (Zenoh router) publishes full-size Panda Reach weights "
        f"({mb:.1f} MB, float32, a new version each time) every {every:g} s; the server process "
        "follows it with `WeightsFollower` on a client session (as `serve --follow`) and serves "
        "on its own router; the client sends 3-camera zstd requests back to back, in rounds "
        "alternating broadcasts paused (quiet) and running (best round by p50 kept). One "
        f"broadcast a second is more than any learner here sends (weights_every = 100 updates: "
        "minutes on these CPUs, seconds on a GPU): the worst case.",
        "",
        "| phase | requests | round trip p50 | round trip p99 | max | policy versions seen |",
        "|---|---|---|---|---|---|",
    ]
    for name, st in f["phases"].items():
        v = st["versions"]
        seen = f"{v[0]}" if len(v) == 1 else f"{v[0]}..{v[-1]} ({len(v)} versions)"
        lines.append(
            f"| {name} | {st['requests']} in {st['wall_s']:.1f} s | {st['p50']:.2f} ms "
            f"| {st['p99']:.2f} ms | {st['max']:.1f} ms | {seen} |"
        )
    q, w = f["phases"]["quiet"], f["phases"]["weights arriving"]
    lines += [
        "",
        f"Reading: a swap-in (load {mb:.1f} MB into the spare networks, in-process, 1 torch "
        f"thread) takes {f['load_ms']['p50']:.0f} ms at p50; it runs in the follower thread "
        "beside the requests, which wait only for the swap of two references. The p50 moves "
        f"from {q['p50']:.2f} to {w['p50']:.2f} ms and the p99 from {q['p99']:.2f} to "
        f"{w['p99']:.2f} ms while weights arrive: the requests that overlap a broadcast share "
        "the cores with its decode (zstd + checksum) and load. The max of either phase is the "
        "shared machine (see its load average), not the swap.",
    ]
    return lines


if __name__ == "__main__":
    main()
