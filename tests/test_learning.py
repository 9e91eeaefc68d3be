"""The paper's claim in miniature, on the real system (issue 30): `mvd-cluster up` on the smoke
task (actors, learner and evaluators as processes over Zenoh; no proprio: the agent's and the
goal's positions come from the pixels alone) learns, and MVD trained on both cameras succeeds
on each camera alone, zero-shot, as a policy trained on one camera does on that camera.

Both runs train side by side, from the same seed, on the `smoke-learn` preset (the smoke task
with networks a little larger than the smoke preset's, measured to learn it within the budget:
mvd/config.py); the final evaluation of each camera set (the evaluators always evaluate the
final step) has EPISODES episodes.
Guards every later change to the update, the replay, the wire and the roles: a change that
breaks learning fails here, where the other cluster tests only see processes.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from cluster_helpers import finish, rows, start_up

STEPS = 2500
EPISODES = 20
SUCCESS = 0.8

pytestmark = [pytest.mark.timeout(600)]


def final_success(run: Path) -> dict[str, float]:
    """camera set -> success rate of its evaluation at the run's last evaluated step."""
    evals = rows(run / "eval.csv")
    assert evals, f"no evaluations in {run}"
    last = max(int(r["env_step"]) for r in evals)
    return {r["camera_set"]: float(r["success_rate"]) for r in evals if int(r["env_step"]) == last}


def test_mvd_on_both_cameras_succeeds_on_each_camera_alone(tmp_path: Path) -> None:
    common = ("--steps", str(STEPS), "--actors", "2", "--eval-every", str(STEPS),
              "--eval-episodes", str(EPISODES))  # fmt: skip
    runs: dict[str, tuple[subprocess.Popen[str], str]] = {
        "mvd": start_up(tmp_path, "mvd", *common, "--method", "mvd", "--evaluators", "each",
                        quick=False, preset="smoke-learn"),
        "single": start_up(tmp_path, "single", *common, "--method", "single", "--cameras",
                           "cam_a", "--evaluators", "cam_a", quick=False, preset="smoke-learn"),
    }  # fmt: skip
    outs = {name: finish(proc, timeout=540) for name, (proc, _) in runs.items()}
    for name, (proc, _) in runs.items():
        assert proc.returncode == 0, outs[name]
    mvd, single = final_success(tmp_path / "mvd"), final_success(tmp_path / "single")
    steps = {int(r["env_step"]) for r in rows(tmp_path / "mvd" / "eval.csv")}
    assert max(steps) >= STEPS, steps
    assert set(mvd) == {"cam_a", "cam_b"} and set(single) == {"cam_a"}
    assert mvd["cam_a"] >= SUCCESS and mvd["cam_b"] >= SUCCESS, (mvd, single)
    assert single["cam_a"] >= SUCCESS, (mvd, single)
