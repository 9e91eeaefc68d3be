"""benchmarks/run_phases.py: a run's pace during its evaluation rounds and between them."""

from __future__ import annotations

import csv
from pathlib import Path

from benchmarks.run_phases import spans, summary

T0 = 1_000.0


def _write_run(run: Path, rounds: list[tuple[int, float, float]], pace: dict[str, float]) -> None:
    """progress.csv every 10 s from T0 (updates from T0 + 20 on), env steps at pace['eval']
    inside a round and pace['train'] outside; eval.csv with two camera sets per round."""
    run.mkdir()
    with (run / "progress.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "env_steps", "updates"])
        steps = 0.0
        for k in range(200):
            t = T0 + 10 * k
            w.writerow([t, int(steps), 0 if t < T0 + 20 else int(steps)])
            inside = any(a <= t < b for _, a, b in rounds)
            steps += 10 * (pace["eval"] if inside else pace["train"])
    with (run / "eval.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "env_step", "camera_set", "wall_s"])
        for step, a, b in rounds:
            w.writerow([b - 20, step, "first_person", b - 20 - a])  # the shorter camera set
            w.writerow([b, step, "all", b - a])


def test_paces_during_and_between_rounds_by_label(tmp_path: Path) -> None:
    run = tmp_path / "run"
    # rounds at [1100, 1200), [1500, 1600), [1900, 2000) (env steps 100, 400, 800)
    rounds = [(100, T0 + 100, T0 + 200), (400, T0 + 500, T0 + 600), (800, T0 + 900, T0 + 1000)]
    _write_run(run, rounds, {"train": 1.0, "eval": 0.5})
    found = spans(run, [(T0 + 350, "B")])
    kinds = [(s.kind, s.env_step, s.label) for s in found]
    # the training before round 1 is left out (no earlier round), and the span cut by the mark
    assert kinds == [
        ("evaluation", 100, "-"),
        ("evaluation", 400, "B"),
        ("training", 800, "B"),
        ("evaluation", 800, "B"),
    ]
    for s in found:
        assert abs(s.pace - (0.5 if s.kind == "evaluation" else 1.0)) < 0.02, s
        assert s.end - s.start == (100 if s.kind == "evaluation" else 300)
    rows = {r["label"]: r for r in summary(found)}
    assert rows["B"]["rounds"] == 2 and rows["B"]["eval_wall_s"] == 100
    assert abs(rows["B"]["pace_overall"] - (50 + 300 + 50) / 500) < 0.02
    assert rows["-"]["pace_between"] is None


def test_a_stopped_run_and_the_random_phase_are_left_out(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _write_run(run, [(0, T0, T0 + 50), (100, T0 + 100, T0 + 200)], {"train": 1.0, "eval": 0.5})
    rows = list(csv.reader((run / "progress.csv").open()))
    # no row from T0 + 100 to T0 + 260 (> GAP_S): the run was stopped in the second round
    kept = [r for r in rows[1:] if not T0 + 100 < float(r[0]) < T0 + 260]
    with (run / "progress.csv").open("w", newline="") as f:
        csv.writer(f).writerows([rows[0], *kept])
    found = spans(run, [])
    # round 0 runs before the first update (T0 + 20); round 1 has the hole; the training
    # between them starts at T0 + 50 and is kept
    assert [(s.kind, s.env_step) for s in found] == [("training", 100)]
