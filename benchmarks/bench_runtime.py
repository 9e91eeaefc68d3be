"""Runtime benchmark (issue 6): actor scaling, end-to-end throughput, weight broadcast latency.

    .venv/bin/python benchmarks/bench_runtime.py [--task panda-reach] [--seconds 20]

1. Env steps/s of 1 and 2 actor processes with the learner paused: each actor steps its env
   (3 cameras, random actions), builds chunks, encodes and publishes them over Zenoh to a
   receiver process that decodes and counts them (what the learner's ingest does).
2. End to end at UTD 1: `mvd-cluster up --actors 2` vs `mvd-cluster serial`, same task and
   budget (small batch, few steps: the learner is the bottleneck on this CPU), wall time and
   env steps/s, plus the policy lag the learner reported.
3. Weight broadcast latency: learner publishes the full policy (encoders + actor) -> an actor
   process receives, decodes (checksum) and loads it into its Policy.

Results go to benchmarks/results/bench_runtime.json; a markdown table is printed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from protocol.zenoh_transport import ZenohSettings

ROOT = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).with_name("mvd-cluster")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _settings(endpoint: str, listen: bool) -> ZenohSettings:
    from protocol.zenoh_transport import ZenohSettings

    if listen:
        return ZenohSettings(mode="router", listen=(endpoint,))
    return ZenohSettings(mode="client", connect=(endpoint,))


def _receiver(endpoint: str, seconds: float, n_actors: int, out: mp.Queue) -> None:
    from protocol import keys
    from protocol.messages import TransitionChunk
    from protocol.receive import ReceiveCounters, receive
    from protocol.zenoh_transport import ZenohTransport

    t = ZenohTransport(_settings(endpoint, listen=True))
    sub = t.subscribe(keys.transitions_all_key("bench"), maxsize=100_000)
    counters = ReceiveCounters()
    steps, first = 0, None
    ready = 0
    deadline = time.monotonic() + seconds + 60
    while time.monotonic() < deadline:
        for msg in receive(sub, None, "bench", counters, expect=TransitionChunk):
            if first is None:
                first = time.monotonic()
            steps += msg.steps
        if first is not None and time.monotonic() - first >= seconds:
            break
        time.sleep(0.002)
        ready += 0
    elapsed = time.monotonic() - (first or time.monotonic())
    out.put({"steps": steps, "seconds": elapsed, "dropped": counters.total_dropped})
    t.close()


def _actor(endpoint: str, index: int, task: str, seconds: float) -> None:
    import torch

    torch.set_num_threads(1)
    from actors.actor import Actor
    from mvd.config import preset
    from protocol import encode, keys
    from protocol.zenoh_transport import ZenohTransport

    cfg = preset(task, run_id="bench", learner={"init_steps": 10**9})  # random actions only
    actor = Actor(cfg, index)
    t = ZenohTransport(_settings(endpoint, listen=False))
    key = keys.transitions_key("bench", actor.name)
    deadline = time.monotonic() + seconds + 5
    while time.monotonic() < deadline:
        chunk = actor.step()
        if chunk is not None:
            t.publish(key, encode(chunk))
    t.close()
    actor.close()


def actor_scaling(task: str, seconds: float) -> dict[str, float]:
    ctx = mp.get_context("spawn")
    out: dict[str, float] = {}
    for n in (1, 2):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        q: mp.Queue = ctx.Queue()
        rx = ctx.Process(target=_receiver, args=(endpoint, seconds, n, q))
        rx.start()
        time.sleep(1.0)
        actors = [ctx.Process(target=_actor, args=(endpoint, k, task, seconds)) for k in range(n)]
        for a in actors:
            a.start()
        res = q.get(timeout=seconds + 120)
        for p in (*actors, rx):
            p.join(30)
            if p.is_alive():
                p.kill()
        out[f"{n}_actor_steps_per_s"] = res["steps"] / max(res["seconds"], 1e-9)
        out[f"{n}_actor_dropped"] = res["dropped"]
        print(f"{n} actor(s): {out[f'{n}_actor_steps_per_s']:.1f} env steps/s", flush=True)
    out["scaling_2_over_1"] = out["2_actor_steps_per_s"] / out["1_actor_steps_per_s"]
    return out


def end_to_end(task: str, steps: int) -> dict[str, float]:
    runs = Path(tempfile.mkdtemp(prefix="bench-runtime-"))
    common = [
        "--preset",
        task,
        "--steps",
        str(steps),
        "--runs-dir",
        str(runs),
        "--init-steps",
        str(steps // 3),
        "--eval-every",
        str(10 * steps),
        "--eval-episodes",
        "1",
        "--set",
        "agent.batch_size=32",
        "--set",
        "learner.weights_every=20",
    ]
    out: dict[str, float] = {}
    for mode, extra in (
        (
            "up",
            [
                "up",
                "--actors",
                "2",
                "--run",
                "up",
                "--no-live",
                "--evaluators",
                "none",
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
            ],
        ),
        ("serial", ["serial", "--run", "serial", "--evaluators", "none"]),
    ):
        t0 = time.monotonic()
        r = subprocess.run([str(EXE), *extra, *common], capture_output=True, text=True)
        wall = time.monotonic() - t0
        if r.returncode != 0:
            raise RuntimeError(f"{mode} failed:\n{r.stdout}\n{r.stderr}")
        if mode == "up":
            lag = _lag(runs / "up" / "progress.csv")
        out[f"{mode}_wall_s"] = wall
        out[f"{mode}_steps_per_s"] = steps / wall
        print(f"{mode}: {steps} env steps in {wall:.1f} s", flush=True)
    out.update(lag)
    out["up_over_serial"] = out["serial_wall_s"] / out["up_wall_s"]
    return out


def _lag(progress_csv: Path) -> dict[str, float]:
    import csv

    with progress_csv.open() as f:
        rows = list(csv.DictReader(f))
    lags = [float(r["policy_lag_avg"]) for r in rows if r["policy_lag_avg"]]
    return {
        "up_policy_lag_avg": sum(lags) / max(len(lags), 1),
        "up_policy_lag_max": max((float(r["policy_lag_max"]) for r in rows), default=0.0),
        "up_utd_final": float(rows[-1]["utd"]),
    }


def _weights_receiver(endpoint: str, task: str, n: int, out: mp.Queue) -> None:
    import torch

    torch.set_num_threads(1)
    from mvd.agents import Policy
    from mvd.config import preset
    from mvd.envs import make_from_config, obs_spec
    from protocol import decode, keys
    from protocol.messages import Weights
    from protocol.zenoh_transport import ZenohTransport

    cfg = preset(task)
    env = make_from_config(cfg.env, seed=0, task_seed=cfg.seed)
    policy = Policy(cfg.agent, obs_spec(env), seed=0)
    env.close()
    t = ZenohTransport(_settings(endpoint, listen=False))
    sub = t.subscribe(keys.weights_key("bench"), maxsize=4)
    out.put("ready")
    lat = []
    for _ in range(n):
        sample = sub.get(timeout=60)
        assert sample is not None
        w = decode(sample.payload)
        assert isinstance(w, Weights)
        policy.load_tensors(w.tensors)
        sent = float(w.sender.split("-")[1]) / 1e6
        lat.append(time.time() - sent)
    out.put(lat)
    t.close()


def weight_latency(task: str, n: int = 5) -> dict[str, float]:
    import numpy as np
    import torch

    from mvd.agents import make_agent
    from mvd.config import preset
    from mvd.envs import make_from_config, obs_spec
    from protocol import encode, keys
    from protocol.messages import Weights
    from protocol.zenoh_transport import ZenohTransport

    cfg = preset(task)
    env = make_from_config(cfg.env, seed=0, task_seed=cfg.seed)
    agent = make_agent(cfg.agent, obs_spec(env), seed=0)
    env.close()
    tensors = {k: v.detach().float().numpy() for k, v in agent.policy_tensors().items()}
    nbytes = sum(t.nbytes for t in tensors.values())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t = ZenohTransport(_settings(endpoint, listen=True))
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_weights_receiver, args=(endpoint, task, n, q))
    p.start()
    assert q.get(timeout=120) == "ready"
    time.sleep(1.0)
    encode_s = []
    for k in range(n):
        t0 = time.perf_counter()
        w = Weights(
            run_id="bench",
            sender=f"learner-{int(time.time() * 1e6)}",
            seq=k,
            policy_version=k + 1,
            tensors=tensors,
        )
        payload = encode(w)
        encode_s.append(time.perf_counter() - t0)
        t.publish(keys.weights_key("bench"), payload)
        time.sleep(1.0)
    lat = q.get(timeout=120)
    p.join(30)
    t.close()
    del torch
    return {
        "weights_mb": nbytes / 1e6,
        "encode_ms": 1e3 * float(np.median(encode_s)),
        "publish_to_loaded_ms_median": 1e3 * float(np.median(lat)),
        "publish_to_loaded_ms_max": 1e3 * float(np.max(lat)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="panda-reach")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--e2e-steps", type=int, default=600)
    ap.add_argument("--skip", default="", help="comma list of: scaling,e2e,weights")
    args = ap.parse_args()
    skip = set(args.skip.split(","))
    res: dict[str, object] = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "task": args.task,
    }
    if "scaling" not in skip:
        res["actor_scaling"] = actor_scaling(args.task, args.seconds)
    if "weights" not in skip:
        res["weights"] = weight_latency(args.task)
        print(res["weights"], flush=True)
    if "e2e" not in skip:
        res["end_to_end"] = end_to_end(args.task, args.e2e_steps)
        print(res["end_to_end"], flush=True)
    out = ROOT / "benchmarks" / "results" / "bench_runtime.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(out.read_text()) if out.exists() else {}
    res = {**previous, **res}  # parts skipped this time keep their last measurement
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
