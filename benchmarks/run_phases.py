"""Where a run's wall time goes, read from its run folder: each evaluation round's wall time, and
the learner's pace (env steps/s) during the round and between it and the previous one.

    .venv/bin/python benchmarks/run_phases.py RUN_DIR [--mark EPOCH=LABEL ...] [--since EPOCH]

A run's evaluators and actors share the learner's cores on one machine; this says what that
costs without touching the run (progress.csv and eval.csv only). `--mark` labels everything
from EPOCH on (until the next mark) for an A/B of a setting changed while the run goes on
(BENCHMARKS.md, "The study's MVD run in place": the roles' nice values). Intervals cut by a
mark are left out of both labels; so are those with a gap over GAP_S (the run stopped) and those
before the first update (the random phase). JSON:
benchmarks/results/run_phases.json; Markdown on stdout (`--write-md`: BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import bisect
import csv
import datetime as dt
import itertools
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, publish  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "run_phases.json"
SECTION = "## A run's wall time by phase (benchmarks/run_phases.py)"
GAP_S = 120.0
"""A pause between two progress rows longer than this: the run was stopped (not a phase)."""


@dataclass(frozen=True)
class Span:
    kind: str
    """'evaluation' (from the first evaluator's start to the last one's end) or 'training'."""
    env_step: int
    """The evaluation's env step (for a training span: the evaluation that ends it)."""
    start: float
    end: float
    steps: int
    """Env steps the learner ingested in the span."""
    label: str

    @property
    def pace(self) -> float:
        return self.steps / max(self.end - self.start, 1e-9)


def _progress(run: Path) -> tuple[list[float], list[int], float]:
    """(row times, env steps, when the first update was done: the random phase before it
    runs no learner, so its spans say nothing of the phases)."""
    times: list[float] = []
    steps: list[int] = []
    first_update = float("inf")
    with (run / "progress.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            times.append(float(row["time"]))
            steps.append(int(row["env_steps"]))
            if int(row["updates"]) > 0:
                first_update = min(first_update, times[-1])
    return times, steps, first_update


def _rounds(run: Path) -> list[tuple[int, float, float]]:
    """(env step, start, end) of each evaluation round, all its camera sets together."""
    by: dict[int, tuple[float, float]] = {}
    with (run / "eval.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            end = float(row["time"])
            start = end - float(row["wall_s"])
            s = int(row["env_step"])
            a, b = by.get(s, (start, end))
            by[s] = (min(a, start), max(b, end))
    return sorted((s, a, b) for s, (a, b) in by.items())


def spans(run: Path, marks: list[tuple[float, str]], since: float = 0.0) -> list[Span]:
    """The run's evaluation rounds and the training between them, labelled by `marks`."""
    times, steps, first_update = _progress(run)
    since = max(since, first_update)
    marks = sorted(marks)

    def at(t: float) -> tuple[float, int]:
        i = min(bisect.bisect_left(times, t), len(times) - 1)
        return times[i], steps[i]

    def label(start: float, end: float) -> str | None:
        names = [name for t, name in marks if t <= start]
        if any(start < t < end for t, _ in marks):
            return None  # a setting changed inside the span
        return names[-1] if names else "-"

    def paused(start: float, end: float) -> bool:
        # from the row at or before `start` to the row at or after `end`
        i = max(bisect.bisect_right(times, start) - 1, 0)
        j = min(bisect.bisect_left(times, end), len(times) - 1)
        seg = times[i : j + 1]
        return any(b - a > GAP_S for a, b in itertools.pairwise(seg))

    out: list[Span] = []
    prev_end: float | None = None
    for env_step, start, end in _rounds(run):
        pieces = [("evaluation", start, end)]
        if prev_end is not None:
            pieces.insert(0, ("training", prev_end, start))
        prev_end = end
        for kind, a, b in pieces:
            (ta, sa), (tb, sb) = at(a), at(b)
            name = label(a, b)
            if a < since or name is None or tb <= ta or paused(a, b):
                continue
            out.append(Span(kind, env_step, ta, tb, sb - sa, name))
    return out


def summary(found: list[Span]) -> list[dict[str, Any]]:
    """Per label: the pace during evaluations and between them, the rounds' wall time and the
    pace over both (the steps of its spans over their time)."""
    rows = []
    for name in dict.fromkeys(s.label for s in found):
        mine = [s for s in found if s.label == name]
        ev = [s for s in mine if s.kind == "evaluation"]
        tr = [s for s in mine if s.kind == "training"]

        def pace(xs: list[Span]) -> float | None:
            t = sum(s.end - s.start for s in xs)
            return sum(s.steps for s in xs) / t if t else None

        rows.append(
            {
                "label": name,
                "rounds": len(ev),
                "eval_wall_s": sum(s.end - s.start for s in ev) / len(ev) if ev else None,
                "pace_during_eval": pace(ev),
                "training_spans": len(tr),
                "pace_between": pace(tr),
                "pace_overall": pace(mine),
            }
        )
    return rows


def _f(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def markdown(r: dict[str, Any]) -> str:
    lines = [
        SECTION,
        "",
        f"`{r['command']}` ({r['date']}; {r['machine']}). Run: `{r['run']}`. The learner's env "
        "steps/s from progress.csv; an evaluation round runs from its first evaluator's start to "
        "its last one's end (eval.csv).",
        "",
        "| label | rounds | round wall s | env steps/s during rounds | between rounds "
        "(spans) | over both |",
        "|---|---|---|---|---|---|",
    ]
    for s in r["summary"]:
        lines.append(
            f"| {s['label']} | {s['rounds']} | {_f(s['eval_wall_s'], '.0f')} | "
            f"{_f(s['pace_during_eval'], '.2f')} | {_f(s['pace_between'], '.2f')} "
            f"({s['training_spans']}) | {_f(s['pace_overall'], '.2f')} |"
        )
    return "\n".join(lines) + "\n"


def _mark(text: str) -> tuple[float, str]:
    t, sep, name = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--mark {text!r}: expected EPOCH=LABEL")
    try:
        return float(t), name
    except ValueError:
        raise argparse.ArgumentTypeError(f"--mark {text!r}: EPOCH must be a number") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a run folder (progress.csv, eval.csv)")
    ap.add_argument("--mark", type=_mark, action="append", default=[], metavar="EPOCH=LABEL")
    ap.add_argument("--since", type=float, default=0.0, help="leave out spans before EPOCH")
    ap.add_argument("--write-md", action="store_true")
    args = ap.parse_args()
    for name in ("progress.csv", "eval.csv"):
        if not (args.run / name).is_file():
            raise SystemExit(f"{args.run}: no {name} (expected a run folder)")
    found = spans(args.run, args.mark, args.since)
    r = {
        "command": "benchmarks/run_phases.py " + " ".join(sys.argv[1:]),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "run": args.run.name,
        "spans": [asdict(s) | {"pace": s.pace} for s in found],
        "summary": summary(found),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(r, indent=2) + "\n")
    publish(markdown(r), SECTION, args.write_md, ROOT)


if __name__ == "__main__":
    main()
