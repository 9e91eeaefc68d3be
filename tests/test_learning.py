"""The paper's claim in miniature, on the real system (issue 30): `mvd-cluster up` on the smoke
task (actors, learner and evaluators as processes over Zenoh; no proprio: the agent's and the
goal's positions come from the pixels alone) learns, and MVD trained on both cameras succeeds
on each camera alone, zero-shot, as a policy trained on one camera does on that camera.

Both runs train side by side on the `smoke-learn` preset (mvd/config.py), evaluated as it says
(every 500 env steps, 20 episodes per camera set, the same goals for every set at a step); MVD
gets 4,500 env steps to the single run's 3,000 (measured below). "Reaches" is read as the
paper's curves are: at some evaluation from FROM on, every camera set of the run at once.
Guards every later change to the update, the replay, the wire and the roles: a change that
breaks learning fails here, where the other cluster tests only see processes.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from cluster_helpers import finish, rows, start_up

from mvd.config import preset

LEARN = preset("smoke-learn")
STEPS = LEARN.total_steps
MVD_STEPS = 4500
"""MVD's budget. Measured (AMD EPYC, 2026-12-23, the best evaluation's worse camera from 1,500
steps on): within 3,000 steps 0.95, 0.75, 0.75, 0.85 in four runs of the test, 0.75, 0.85,
0.90 for seeds 0-2 (0.8 would fail every other run); within 4,500 steps 0.90, 1.00, 1.00
(seeds 0-2, `up --preset smoke-learn --method mvd --evaluators each --steps 4500`). MVD climbs
more slowly than the single-camera run, which is at 1.00 from 1,500 steps in every run."""
FROM = 1500
SUCCESS = 0.8
"""Issue 30's bar, for both runs: MVD on each camera alone, single cam_a on cam_a."""

pytestmark = [pytest.mark.timeout(600)]


def by_step(run: Path) -> dict[int, dict[str, float]]:
    """env step -> camera set -> success rate, for the evaluations from FROM on."""
    out: dict[int, dict[str, float]] = {}
    for r in rows(run / "eval.csv"):
        if int(r["env_step"]) >= FROM:
            out.setdefault(int(r["env_step"]), {})[r["camera_set"]] = float(r["success_rate"])
    assert out, f"no evaluations from {FROM} in {run}"
    return out


def best(evals: dict[int, dict[str, float]], sets: set[str]) -> float:
    """The best evaluation's worst camera set (every set of `sets` evaluated at that step)."""
    return max(min(v[c] for c in sets) for v in evals.values() if sets <= set(v))


def test_mvd_on_both_cameras_succeeds_on_each_camera_alone(tmp_path: Path) -> None:
    common = ("--actors", "2")  # the budget and the evaluations: the preset's
    runs: dict[str, tuple[subprocess.Popen[str], str]] = {
        "mvd": start_up(
            tmp_path,
            "mvd",
            *common,
            "--method",
            "mvd",
            "--evaluators",
            "each",
            "--steps",
            str(MVD_STEPS),
            quick=False,
            preset="smoke-learn",
        ),
        "single": start_up(
            tmp_path,
            "single",
            *common,
            "--method",
            "single",
            "--cameras",
            "cam_a",
            "--evaluators",
            "cam_a",
            quick=False,
            preset="smoke-learn",
        ),
    }
    outs = {name: finish(proc, timeout=540) for name, (proc, _) in runs.items()}
    for name, (proc, _) in runs.items():
        assert proc.returncode == 0, outs[name]
    mvd, single = by_step(tmp_path / "mvd"), by_step(tmp_path / "single")
    assert max(mvd) >= MVD_STEPS and max(single) >= STEPS, (mvd, single)  # the final evaluations
    assert best(mvd, {"cam_a", "cam_b"}) >= SUCCESS, mvd  # each camera alone, zero-shot
    assert best(single, {"cam_a"}) >= SUCCESS, single
