"""What a slow, lossy link costs a run (issue 35): the same smoke run (learner + 1 actor,
QUICK's quarter update per env step, 2,000 env steps) with the actor connected straight to the
learner and through tests/fault_proxy.py (200 ms each way, 10 Mbit/s, a connection reset 1 %
of seconds). Prints a markdown row per link: wall time, env steps/s, the policy lag the learner
measured (mean of progress.csv's policy_lag_avg, in policy versions), resets, bytes.

    .venv/bin/python benchmarks/bench_lossy_link.py [--steps 2000]
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from cluster_helpers import EXE, QUICK, free_port  # noqa: E402
from fault_proxy import FaultProxy  # noqa: E402

LOSSY: dict[str, Any] = {"latency_s": 0.2, "rate_bps": 10e6, "reset_per_s": 0.01}  # FaultProxy's


def one_run(folder: Path, steps: int, lossy: bool) -> dict[str, float]:
    runs = folder / "runs"
    common = ["--preset", "smoke", "--run", "b", "--runs-dir", str(runs)]
    port = free_port()
    actor_port = free_port() if lossy else port
    proxy = FaultProxy(actor_port, port, seed=1, **LOSSY).start() if lossy else None
    quiet: dict[str, Any] = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    t0 = time.monotonic()
    budget = ["--set", f"total_steps={steps}", "--listen", f"tcp/127.0.0.1:{port}"]
    learner = subprocess.Popen([str(EXE), "learner", *common, *QUICK, *budget], **quiet)
    connect = ["--connect", f"tcp/127.0.0.1:{actor_port}"]
    actor = subprocess.Popen([str(EXE), "actor", *common, *connect], **quiet)
    learner.wait(600)
    actor.wait(60)
    wall = time.monotonic() - t0
    if proxy is not None:
        proxy.stop()
    with (runs / "b" / "progress.csv").open() as f:
        progress = list(csv.DictReader(f))
    lags = [float(r["policy_lag_avg"]) for r in progress if r["policy_lag_avg"]]
    moved = proxy.stats["bytes_up"] + proxy.stats["bytes_down"] if proxy else 0
    return {
        "wall_s": wall,
        "steps": float(progress[-1]["env_steps"]),
        "lag": sum(lags) / len(lags) if lags else float("nan"),
        "resets": float(proxy.stats["resets"]) if proxy else 0.0,
        "mb": moved / 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    print("| link | wall s | env steps/s | policy lag (versions) | resets | MB through the proxy |")
    print("|---|---|---|---|---|---|")
    for name, lossy in (("direct", False), ("200 ms, 10 Mbit/s, resets 1 %/s", True)):
        with tempfile.TemporaryDirectory() as tmp:
            r = one_run(Path(tmp), args.steps, lossy)
        print(
            f"| {name} | {r['wall_s']:.1f} | {r['steps'] / r['wall_s']:.0f} | {r['lag']:.2f} "
            f"| {r['resets']:.0f} | {r['mb']:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
