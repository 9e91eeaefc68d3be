"""What a process's exit costs (issue 15): the garbage collections of Python's shutdown over a
process with torch loaded, with and without `runtime.process.exit_without_final_gc` (what
`python -m deploy.roles` and the `mvd-cluster` script call first).

    .venv/bin/python benchmarks/bench_process_exit.py --repeats 5 --write-md
    .venv/bin/python benchmarks/bench_process_exit.py --render --write-md   # from the saved JSON

Each sample is one fresh interpreter that does what a learner process does before its loop
(imports torch and the role modules, builds the smoke preset's `Learner`, whose Adam imports
torch._dynamo) and then exits; "CPU s" is the child's user + system time (os.wait4), "wall s"
from start to reaped. The two variants alternate, so that a change of load hits both.
Results: benchmarks/results/process_exit.json.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, measured_or_saved, publish  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "process_exit.json"
SECTION = "## Process exit (benchmarks/bench_process_exit.py, issue 15)"
BODY = (
    "import learner.worker, actors.worker\n"
    "from learner.core import Learner\n"
    "from mvd.config import preset\n"
    "from mvd.envs import obs_spec_of\n"
    "cfg = preset('smoke', runs_dir={runs!r})\n"
    "Learner(cfg, obs_spec_of(cfg.env))\n"
)
VARIANTS = {
    "Python's shutdown": "",
    "exit_without_final_gc": "from runtime.process import exit_without_final_gc\n"
    "exit_without_final_gc()\n",
}


def sample(code: str) -> tuple[float, float]:
    """(CPU s, wall s) of one interpreter running `code`."""
    env = {**os.environ, "MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"sample failed with status {proc.returncode}")
    return usage.ru_utime + usage.ru_stime, wall


def measure(repeats: int) -> dict[str, Any]:
    samples: dict[str, list[tuple[float, float]]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory() as runs:
        for _ in range(repeats):
            for name, first in VARIANTS.items():
                samples[name].append(sample(first + BODY.format(runs=runs)))
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "repeats": repeats,
        "samples": samples,
    }


def render(r: dict[str, Any]) -> str:
    rows = []
    base = statistics.median(c for c, _ in r["samples"]["Python's shutdown"])
    for name, pts in r["samples"].items():
        cpu = statistics.median(c for c, _ in pts)
        wall = statistics.median(w for _, w in pts)
        saved = "-" if name == "Python's shutdown" else f"{base - cpu:.2f}"
        rows.append(f"| {name} | {cpu:.2f} | {wall:.2f} | {saved} |")
    saved = base - statistics.median(c for c, _ in r["samples"]["exit_without_final_gc"])
    return "\n".join(
        [
            SECTION,
            "",
            "Command: `.venv/bin/python benchmarks/bench_process_exit.py --repeats "
            f"{r['repeats']} --write-md`. Machine: {r['machine']}. Date: {r['date']}. JSON: "
            "`benchmarks/results/process_exit.json`.",
            "",
            "One interpreter as a learner process before its loop (torch, the role modules, the "
            "smoke `Learner` with its Adam, which imports torch._dynamo), then its exit; medians "
            f"of {r['repeats']} samples per variant, alternating:",
            "",
            "| exit | CPU s | wall s | CPU s saved |",
            "|---|---|---|---|",
            *rows,
            "",
            f"Reading: Python's shutdown spends {saved:.2f} s of CPU per such process in garbage "
            "collections over objects that are about to go; every role process and every "
            "`mvd-cluster` command skips them (`gc.freeze()` as the last exit handler). A smoke "
            "`up` has 3-7 such processes (an actor or evaluator saves less: no torch._dynamo).",
        ]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--render", action="store_true", help="from the saved JSON")
    ap.add_argument("--write-md", action="store_true", help="update BENCHMARKS.md")
    args = ap.parse_args()
    r = measured_or_saved(RESULTS, args.render, lambda: measure(args.repeats))
    publish(render(r), SECTION, args.write_md, ROOT)


if __name__ == "__main__":
    main()
