"""Soak test (issue 8): a long `mvd-cluster up --actors 2`, resident memory of every process
sampled every minute, dropped counts and restarts followed.

    .venv/bin/python benchmarks/soak.py [--minutes 20] [--preset smoke]

The replay capacity is set small (`--capacity`) so that it fills early and the RSS curve shows
whether anything grows once it is full. Writes benchmarks/results/soak.json and prints a table.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import cast

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine  # noqa: E402

EXE = Path(sys.executable).with_name("mvd-cluster")


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20
    except OSError:
        return float("nan")


def children(config: Path) -> dict[str, int]:
    """role name -> pid of the cluster's processes (from their command lines)."""
    out = subprocess.run(
        ["pgrep", "-af", "--", f"--config {config}"], capture_output=True, text=True
    )
    procs: dict[str, int] = {}
    for line in out.stdout.splitlines():
        pid, _, cmd = line.partition(" ")
        if " learner " in f" {cmd} ":
            procs["learner"] = int(pid)
        elif " actor " in cmd:
            procs["actor" + cmd.split("--index ")[1].split()[0]] = int(pid)
        elif " evaluator " in cmd:
            procs["eval-" + cmd.split("--cameras ")[1].split()[0]] = int(pid)
    return procs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--capacity", type=int, default=3000)
    args = ap.parse_args()
    runs = Path(tempfile.mkdtemp(prefix="soak-"))
    run = runs / "soak"
    up = subprocess.Popen(
        [
            str(EXE),
            "up",
            "--preset",
            args.preset,
            "--actors",
            "2",
            "--run",
            "soak",
            "--runs-dir",
            str(runs),
            "--steps",
            "100000000",
            "--no-live",
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--set",
            f"learner.replay_capacity={args.capacity}",
            "--set",
            "learner.checkpoint_every_s=120",
            "--eval-every",
            "2000",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    samples: list[dict[str, object]] = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < args.minutes * 60:
            time.sleep(60 if samples else 30)
            procs = children(run / "config.json")
            rows = list(csv.DictReader((run / "progress.csv").open()))
            last = rows[-1] if rows else {}
            sample = {
                "minute": round((time.monotonic() - t0) / 60, 1),
                "rss_mb": {k: round(rss_mb(p), 1) for k, p in sorted(procs.items())},
                "env_steps": int(last.get("env_steps", 0)),
                "replay_size": int(last.get("replay_size", 0)),
                "dropped": int(last.get("dropped", 0)),
            }
            samples.append(sample)
            print(json.dumps(sample), flush=True)
    finally:
        up.send_signal(2)
        try:
            out, _ = up.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            up.kill()
            out, _ = up.communicate()
    restarts = out.count("restarting ")
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": machine(),
        "preset": args.preset,
        "replay_capacity": args.capacity,
        "minutes": args.minutes,
        "restarts": restarts,
        "samples": samples,
    }
    path = ROOT / "benchmarks" / "results" / "soak.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    rss_of = [cast(dict[str, float], s["rss_mb"]) for s in samples]
    names = sorted({k for rss in rss_of for k in rss})
    print("| minute | env steps | replay | dropped | " + " | ".join(names) + " |")
    for s, rss in zip(samples, rss_of, strict=True):
        print(
            f"| {s['minute']} | {s['env_steps']} | {s['replay_size']} | {s['dropped']} | "
            + " | ".join(str(rss.get(n, "-")) for n in names)
            + " |"
        )
    print(f"restarts: {restarts}")


if __name__ == "__main__":
    main()
