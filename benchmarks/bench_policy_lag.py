"""Policy lag (issue 13): how old the actors' weights are, in updates, per `weights_every`, and
what a weight broadcast costs.

    .venv/bin/python benchmarks/bench_policy_lag.py [--every 5,10,20,50,100] [--actors 1,2]
        [--chunk-steps 10] [--steps 1600] [--init-steps 1000] [--threads 1] [--only lag|cost]
        [--image-size 32]

1. Lag: `mvd-cluster up` on Panda Reach (the preset: 3 cameras, MVD, the paper's 84 px networks,
   batch 128, UTD 1; `--image-size` another image size), no evaluators, for each (actors,
   weights_every); stopped once the actors have spent `--steps`. The learner's progress.csv
   gives the lag in updates (`policy_lag_updates_*`: updates from the broadcast of the weights a
   chunk is stamped with to the chunk's ingest) and in versions, over the steady state (from the
   first row where the actors are back at the rate limiter's bound after the start-up burst, to
   the end of the budget; the running means are differenced). That is staleness at ingest: a
   chunk is stamped with the version of its first step, and at UTD 1 its steps are spread over
   about `chunk_steps` x actors updates (and a pause, when it straddles one). With
   `--chunk-steps 1` each chunk is one step, sent at once, so the lag at ingest is the acting
   lag + 1 (the update in progress when it arrives): that is the number the default is chosen
   on.
2. Cost: in one process, the learner's `weights_message()` (tensors to numpy) + `encode` +
   Zenoh `publish`, and in an actor-like client process, `decode` (checksum) + `Policy.
   load_tensors`, for the same full-size policy.

The learner runs with one torch thread (`--threads`): the machine is shared, and the lag in
updates depends on the order of events, not on the update's speed, as long as an update is
slower than an env step and a broadcast's delivery (true on this CPU). Results:
benchmarks/results/policy_lag.json (merged with earlier runs); a markdown table is printed.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine  # noqa: E402

EXE = Path(sys.executable).with_name("mvd-cluster")
OUT = ROOT / "benchmarks" / "results" / "policy_lag.json"
TASK = "panda-reach"
MAX_AHEAD = 200  # learner.max_ahead, the default
PRESET_IMAGE_SIZE = 84  # the panda-reach preset's (rows without "image_size" are at it)


# -- 1. lag in real runs ---------------------------------------------------------------------
def lag_run(
    runs: Path,
    actors: int,
    every: int,
    steps: int,
    init_steps: int,
    chunk_steps: int,
    threads: int,
    image_size: int | None = None,
) -> dict[str, Any]:
    name = f"lag-a{actors}-w{every}-c{chunk_steps}" + (f"-{image_size}px" if image_size else "")
    argv = [
        str(EXE),
        "up",
        "--preset",
        TASK,
        "--actors",
        str(actors),
        "--evaluators",
        "none",
        "--steps",
        str(steps),
        "--init-steps",
        str(init_steps),
        "--run",
        name,
        "--runs-dir",
        str(runs),
        "--no-live",
        "--set",
        f"network.listen=tcp/127.0.0.1:{free_port()}",
        "--set",
        f"learner.weights_every={every}",
        "--set",
        f"actor.chunk_steps={chunk_steps}",
        "--set",
        "learner.log_every=10",
        "--set",
        f"agent.threads={threads}",
        "--set",
        "learner.checkpoint_every_s=100000",  # only the final one
        "--set",
        "learner.save_replay=false",
    ]
    if image_size:
        argv += ["--set", f"env.image_size={image_size}"]
    t0 = time.monotonic()
    log = (runs / f"{name}.log").open("w")
    up = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    progress = runs / name / "progress.csv"
    # once the actors have spent the budget no chunk comes: stop instead of waiting for the
    # learner's remaining updates (SIGTERM: the supervisor stops every process, the learner
    # writes its final progress row)
    while up.poll() is None:
        time.sleep(5.0)
        rows = list(csv.DictReader(progress.open())) if progress.exists() else []
        if rows and int(rows[-1]["env_steps"]) >= steps:
            up.terminate()
            up.wait(120)
    wall = time.monotonic() - t0
    rows = list(csv.DictReader(progress.open()))
    if int(rows[-1]["env_steps"]) < steps:
        raise RuntimeError(f"{name} failed (exit {up.returncode}): see {runs / name}.log")
    last = rows[-1]
    # env steps ingested beyond what the updates consumed (UTD 1): the rate limiter's max_ahead,
    # plus what actors step on a stale progress report (a burst during the first, slow update)
    ahead = [int(r["env_steps"]) - init_steps - int(r["updates"]) for r in rows]
    # steady state: from the first row (after 20 updates) where the actors are back at the
    # rate limiter's bound, to the last row before the budget is spent
    bound = MAX_AHEAD + chunk_steps * actors
    start = next(i for i, r in enumerate(rows) if int(r["updates"]) >= 20 and ahead[i] <= bound)
    end = max(i for i, r in enumerate(rows) if int(r["env_steps"]) < steps)
    a, b = rows[start], rows[end]
    ups = (int(b["updates"]) - int(a["updates"])) / max(float(b["time"]) - float(a["time"]), 1e-9)

    # policy_lag_updates_avg is the mean over every chunk since init_steps (fewer than the
    # learner's window of 1000 here), each chunk_steps long: difference the running sums
    def lag_sum(r: dict[str, Any], col: str) -> tuple[float, float]:
        n = (int(r["env_steps"]) - init_steps) / chunk_steps
        return n, n * float(r[col])

    (na, sa), (nb, sb) = lag_sum(a, "policy_lag_updates_avg"), lag_sum(b, "policy_lag_updates_avg")
    (_, va), (_, vb) = lag_sum(a, "policy_lag_avg"), lag_sum(b, "policy_lag_avg")
    assert int(last["env_steps"]) - init_steps < 1000 * chunk_steps, "past the learner's window"
    steady_ahead = ahead[start : end + 1]
    out = {
        "actors": actors,
        "weights_every": every,
        "chunk_steps": chunk_steps,
        "image_size": image_size or PRESET_IMAGE_SIZE,
        "steps": steps,
        "init_steps": init_steps,
        "wall_s": round(wall, 1),
        "updates": int(last["updates"]),
        "broadcasts": int(last["policy_version"]),
        "utd": float(last["utd"]),
        "steady_updates": [int(a["updates"]), int(b["updates"])],
        "steady_chunks": int(nb - na),
        "lag_updates_avg": (sb - sa) / max(nb - na, 1e-9),
        "lag_updates_avg_whole_run": float(last["policy_lag_updates_avg"]),
        "lag_updates_max": int(float(last["policy_lag_updates_max"])),
        "lag_versions_avg": (vb - va) / max(nb - na, 1e-9),
        "lag_versions_max": int(last["policy_lag_max"]),
        "updates_per_s": ups,
        "threads": threads,
        "ahead_avg": statistics.mean(steady_ahead),
        "ahead_max": max(steady_ahead),
        "ahead_max_whole_run": max(ahead),
        "dropped": int(last["dropped"]),
    }
    print(json.dumps(out), flush=True)
    return out


# -- 2. cost of one broadcast -----------------------------------------------------------------
def _client(endpoint: str, n: int, q: mp.Queue) -> None:
    import torch

    torch.set_num_threads(1)  # as an actor
    from mvd.agents import Policy
    from mvd.config import preset
    from mvd.envs import make_from_config, obs_spec
    from protocol import decode, keys
    from protocol.messages import Weights
    from protocol.zenoh_transport import ZenohSettings, ZenohTransport

    cfg = preset(TASK, run_id="bench")
    env = make_from_config(cfg.env, seed=0, task_seed=cfg.seed)
    policy = Policy(cfg.agent, obs_spec(env), seed=0)
    env.close()
    t = ZenohTransport(ZenohSettings(mode="client", connect=(endpoint,)))
    sub = t.subscribe(keys.weights_key("bench"), maxsize=4)
    q.put("ready")
    res: dict[str, list[float]] = {"arrive_ms": [], "decode_ms": [], "load_ms": []}
    for _ in range(n):
        sample = sub.get(timeout=120)
        assert sample is not None
        t_arrive = time.time()
        t0 = time.perf_counter()
        w = decode(sample.payload, expected_run="bench")
        t1 = time.perf_counter()
        assert isinstance(w, Weights)
        policy.load_tensors(w.tensors)
        t2 = time.perf_counter()
        res["arrive_ms"].append(1e3 * (t_arrive - float(w.sender.split("-")[1]) / 1e6))
        res["decode_ms"].append(1e3 * (t1 - t0))
        res["load_ms"].append(1e3 * (t2 - t1))
    q.put(res)
    t.close()


def broadcast_cost(n: int = 10) -> dict[str, float]:
    import dataclasses

    from learner.core import Learner
    from mvd.config import preset
    from mvd.envs import obs_spec_of
    from protocol import encode, keys
    from protocol.zenoh_transport import ZenohSettings, ZenohTransport

    cfg = preset(TASK, run_id="bench", learner={"replay_capacity": 1000})
    learner = Learner(cfg, obs_spec_of(cfg.env))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t = ZenohTransport(ZenohSettings(mode="router", listen=(endpoint,)))
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_client, args=(endpoint, n, q))
    p.start()
    assert q.get(timeout=300) == "ready"
    time.sleep(1.0)
    parts: dict[str, list[float]] = {"message_ms": [], "encode_ms": [], "publish_ms": []}
    nbytes = wire = 0
    for _ in range(n):
        t0 = time.perf_counter()
        w = learner.weights_message()
        t1 = time.perf_counter()
        # the send time travels in the sender name (both processes share the clock)
        w = dataclasses.replace(w, sender=f"learner-{int(time.time() * 1e6)}")
        payload = encode(w)
        t2 = time.perf_counter()
        t.publish(keys.weights_key("bench"), payload)
        t3 = time.perf_counter()
        parts["message_ms"].append(1e3 * (t1 - t0))
        parts["encode_ms"].append(1e3 * (t2 - t1))
        parts["publish_ms"].append(1e3 * (t3 - t2))
        nbytes = sum(a.nbytes for a in w.tensors.values())
        wire = len(payload)
        time.sleep(1.0)
    client = q.get(timeout=300)
    p.join(30)
    t.close()
    med = {k: statistics.median(v) for k, v in {**parts, **client}.items()}
    out = {
        "weights_mb": nbytes / 1e6,
        "wire_mb": wire / 1e6,
        **{f"{k}_median": round(v, 1) for k, v in med.items()},
        "learner_ms_median": round(med["message_ms"] + med["encode_ms"] + med["publish_ms"], 1),
        "actor_ms_median": round(med["decode_ms"] + med["load_ms"], 1),
        "arrive_ms_max": round(max(client["arrive_ms"]), 1),
    }
    print(json.dumps(out), flush=True)
    return out


# -- report -----------------------------------------------------------------------------------
def _px(r: dict[str, Any]) -> int:
    return int(r.get("image_size", PRESET_IMAGE_SIZE))


def _key(r: dict[str, Any]) -> tuple[int, int, int, int, int]:
    return (_px(r), r["actors"], r["weights_every"], r["chunk_steps"], r.get("threads", 1))


def table(lag: list[dict[str, Any]], cost: dict[str, float] | None) -> str:
    lines = [
        "| px | learner threads | actors | weights_every | chunk_steps "
        "| lag avg (updates) | lag max (updates) "
        "| lag avg / max (versions) | broadcasts | updates/s "
        "| run-ahead avg / max (steps) | run-ahead max, whole run (steps) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(lag, key=lambda r: (_px(r), r["chunk_steps"], r["actors"], r["weights_every"])):
        lines.append(
            f"| {_px(r)} | {r.get('threads', 1)} | {r['actors']} | {r['weights_every']} "
            f"| {r['chunk_steps']} "
            f"| {r['lag_updates_avg']:.1f} | {r['lag_updates_max']} "
            f"| {r['lag_versions_avg']:.2f} / {r['lag_versions_max']} | {r['broadcasts']} "
            f"| {r['updates_per_s']:.3f} | {r['ahead_avg']:.0f} / {r['ahead_max']} "
            f"| {r['ahead_max_whole_run']} |"
        )
    if cost:
        lines += [
            "",
            f"Broadcast ({cost['weights_mb']:.1f} MB float32, {cost['wire_mb']:.1f} MB on the "
            f"wire), medians: learner {cost['learner_ms_median']} ms (weights_message "
            f"{cost['message_ms_median']}, encode {cost['encode_ms_median']}, publish "
            f"{cost['publish_ms_median']}); actor {cost['actor_ms_median']} ms (decode "
            f"{cost['decode_ms_median']}, load_tensors {cost['load_ms_median']}); publish -> "
            f"arrived {cost['arrive_ms_median']} ms median, {cost['arrive_ms_max']} max.",
        ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--every", default="5,10,20,50,100", help="weights_every values")
    ap.add_argument("--actors", default="1,2", help="actor counts")
    ap.add_argument("--chunk-steps", type=int, default=10)
    ap.add_argument("--steps", type=int, default=1600)
    ap.add_argument("--init-steps", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1, help="learner torch threads")
    ap.add_argument("--only", choices=("lag", "cost"), default=None)
    ap.add_argument(
        "--image-size",
        type=int,
        default=None,
        help=f"env.image_size (the preset: {PRESET_IMAGE_SIZE})",
    )
    args = ap.parse_args()
    res: dict[str, Any] = json.loads(OUT.read_text()) if OUT.exists() else {}
    lag: list[dict[str, Any]] = res.get("lag", [])
    if args.only != "cost":
        runs = Path(tempfile.mkdtemp(prefix="bench-lag-"))
        for n in map(int, args.actors.split(",")):
            for every in map(int, args.every.split(",")):
                r = lag_run(
                    runs,
                    n,
                    every,
                    args.steps,
                    args.init_steps,
                    args.chunk_steps,
                    args.threads,
                    args.image_size,
                )
                lag = [x for x in lag if _key(x) != _key(r)]
                lag.append({**r, "date": time.strftime("%Y-%m-%d %H:%M"), "machine": machine()})
                res["lag"] = lag
                OUT.parent.mkdir(parents=True, exist_ok=True)
                OUT.write_text(json.dumps(res, indent=2) + "\n")  # after every run: runs are long
    if args.only != "lag":
        res["cost"] = {**broadcast_cost(), "machine": machine()}
        OUT.write_text(json.dumps(res, indent=2) + "\n")
    print(table(lag, res.get("cost")))


if __name__ == "__main__":
    main()
