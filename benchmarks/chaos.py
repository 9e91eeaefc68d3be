"""A chaos schedule (issue 35): one long smoke run (`up --actors 2 --evaluators all`, the
faults suite's `Cluster`) and a seeded schedule of faults on any role: SIGKILL, SIGTERM, or
SIGSTOP for 5-15 s then SIGCONT, of the learner, either actor or an evaluator, one every
`--mean-gap-s` on average. At the end (Ctrl-C of `up`: a final checkpoint):

- env steps produced (the actors' heartbeats, per process) vs ingested (the learner's) vs lost,
  and the learner's sequence gaps;
- every checkpoint readable;
- the RSS of every role flat: its largest in the run's last quarter over its largest in the
  second quarter (restarted processes count under their role);
- the evaluation schedule intact: the all-camera evaluator's env steps never further apart than
  two evaluation intervals (a killed evaluator misses at most one).

Not in the schedule yet: partitions, a full disk and a learner host restart (each has its own
test: tests/test_partition.py, benchmarks/faults.py's disk case, tests/test_faults.py).

    .venv/bin/python benchmarks/chaos.py --minutes 120 --seed 0     # the BENCHMARKS.md run
    .venv/bin/python benchmarks/chaos.py --minutes 3                # what tests/test_chaos.py runs
Prints JSON (the result) last; `--write` puts a section into BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_section  # noqa: E402
from benchmarks.faults import Cluster  # noqa: E402

SECTION = "## Chaos schedule (benchmarks/chaos.py, issue 35)"
ROLES = ("learner", "actor0", "actor1", "evaluator")
FAULTS = ("SIGKILL", "SIGTERM", "SIGSTOP")
EVAL_EVERY = 200  # the smoke preset's


@dataclass(frozen=True)
class Fault:
    at_s: float
    role: str
    fault: str
    stop_s: float


def schedule(seed: int, minutes: float, mean_gap_s: float) -> list[Fault]:
    """Faults from 20 s in until a minute before the end, exponential gaps (seeded)."""
    rng = random.Random(seed)
    out, t = [], 20.0
    while t < minutes * 60 - 60:
        out.append(Fault(round(t, 1), rng.choice(ROLES), rng.choice(FAULTS),
                         round(rng.uniform(5, 15), 1)))  # fmt: skip
        t += rng.expovariate(1.0 / mean_gap_s)
    return out


@dataclass
class Outcome:
    minutes: float
    seed: int
    faults: list[dict[str, object]] = field(default_factory=list)
    injected: int = 0
    produced: int = 0
    ingested: int = 0
    lost: int = 0
    seq_gaps: int = 0
    restarts: int = 0
    checkpoints: int = 0
    unreadable: int = 0
    rss_ratio: dict[str, float] = field(default_factory=dict)
    max_eval_gap: int = 0
    exit: int | None = None


def rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def run(minutes: float, seed: int, mean_gap_s: float, runs: Path) -> Outcome:
    from mvd.checkpoint import list_checkpoints, load_latest

    plan = schedule(seed, minutes, mean_gap_s)
    out = Outcome(minutes, seed, [asdict(f) for f in plan])
    c = Cluster(runs, "chaos", 10_000_000, True, checkpoint_every_s=10.0, evaluators="all")
    samples: list[tuple[float, str, int]] = []
    t0 = time.monotonic()
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(5.0):
            for role in ROLES:
                for pid in c.pids(role):
                    samples.append((time.monotonic() - t0, role, rss_kib(pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        for f in plan:
            while time.monotonic() - t0 < f.at_s:
                time.sleep(0.2)
            alive = c.pids(f.role)
            if not alive:
                continue
            pid = alive[0]
            os.kill(pid, getattr(signal, f.fault))
            out.injected += 1
            print(f"{time.monotonic() - t0:7.1f} s: {f.fault} {f.role} ({pid})", flush=True)
            if f.fault == "SIGSTOP":
                time.sleep(f.stop_s)
                for p in c.pids(f.role):
                    os.kill(p, signal.SIGCONT)
        while time.monotonic() - t0 < minutes * 60:
            time.sleep(0.5)
    finally:
        stop.set()
        sampler.join(10)
        c.close()  # Ctrl-C: the run stops with a final checkpoint
    out.exit = c.proc.returncode
    time.sleep(1.0)
    log = "".join(c.output)
    out.restarts = log.count("restarting ")
    out.produced = sum(c.steps.values())
    if c.progress is not None:
        out.ingested = c.progress.env_steps
        out.seq_gaps = int(c.progress.drops.get("seq_gaps", 0))
    found = load_latest(c.folder / "checkpoints")
    if found is not None:  # the final one: what a resume starts from
        out.ingested = max(out.ingested, int(found[1]["counters"]["env_steps"]))
        out.seq_gaps = int(found[1]["counters"]["seq_gaps"])
    out.lost = max(0, out.produced - out.ingested)
    ckpts = list_checkpoints(c.folder / "checkpoints")
    out.checkpoints = len(ckpts)
    out.unreadable = len(list((c.folder / "checkpoints").glob("*.corrupt")))
    end = max((t for t, _, _ in samples), default=0.0)
    for role in ROLES:
        mid = [k for t, r, k in samples if r == role and end / 4 <= t < end / 2]
        late = [k for t, r, k in samples if r == role and t >= 3 * end / 4]
        if mid and late and max(mid) > 0:
            out.rss_ratio[role] = round(max(late) / max(mid), 3)
    with (c.folder / "eval.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["camera_set"] == "all"]
    steps = sorted({int(r["env_step"]) for r in rows})
    gaps = [b - a for a, b in itertools.pairwise(steps)]
    out.max_eval_gap = max(gaps, default=0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mean-gap-s", type=float, default=45.0)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        o = run(args.minutes, args.seed, args.mean_gap_s, Path(tmp))
    result = asdict(o)
    if args.write:
        text = (
            f"{SECTION}\n\n"
            f"`.venv/bin/python benchmarks/chaos.py --minutes {args.minutes:g} --seed "
            f"{args.seed} --write` on {time.strftime('%Y-%m-%d')}, {machine()}.\n\n"
            f"| faults injected | restarts | produced | ingested | lost | seq gaps | "
            f"checkpoints (unreadable) | RSS late/mid by role | largest evaluation gap |\n"
            f"|---|---|---|---|---|---|---|---|---|\n"
            f"| {o.injected} | {o.restarts} | {o.produced:,} | {o.ingested:,} | {o.lost:,} | "
            f"{o.seq_gaps} | {o.checkpoints} ({o.unreadable}) | "
            f"{', '.join(f'{k} {v:.2f}' for k, v in o.rss_ratio.items())} | "
            f"{o.max_eval_gap} env steps (every {EVAL_EVERY}) |\n"
        )
        write_section(ROOT / "BENCHMARKS.md", SECTION, text)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
