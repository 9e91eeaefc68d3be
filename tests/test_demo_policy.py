"""The policies `make demo` opens with (issue 30): they load with this code and succeed on
every camera set they are shown on (offline evaluation, 20 deterministic episodes per set):
demo/smoke-mvd, trained on both cameras of the smoke task, on both and on each camera alone;
demo/panda-reach-first_person, the learning study's single first_person run on Panda Reach
(32 px), on its camera. A change that breaks loading them, or their behaviour, fails here:
export new ones (how each was made: its README)."""

from __future__ import annotations

import csv
from pathlib import Path

from cluster_helpers import cli_here

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "demo"


def _success(policy: Path, tmp_path: Path, *camera_sets: str) -> dict[str, float]:
    """camera set -> final-step success of 20 deterministic episodes (seed 7)."""
    assert sum(p.stat().st_size for p in policy.iterdir()) < 20 * 2**20  # the bound
    out = tmp_path / "eval.csv"
    sets = [a for c in camera_sets for a in ("--cameras", c)]
    r = cli_here(
        "evaluate", "--checkpoint", str(policy), *sets, "--episodes", "20", "--seed", "7",
        "--csv", str(out),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    with out.open() as f:
        return {row["camera_set"]: float(row["success_rate"]) for row in csv.DictReader(f)}


def test_the_shipped_smoke_policy_succeeds_on_every_camera_set(tmp_path: Path) -> None:
    rows = _success(DEMO / "smoke-mvd", tmp_path, "all", "each")
    assert set(rows) == {"all", "cam_a", "cam_b"}
    assert min(rows.values()) >= 0.8, rows


def test_the_shipped_panda_policy_reaches_the_goal_on_its_camera(tmp_path: Path) -> None:
    """~1 min: 20 Panda Reach episodes with the paper's render at 32 px."""
    rows = _success(DEMO / "panda-reach-first_person", tmp_path, "all")
    assert set(rows) == {"first_person"}
    assert rows["first_person"] >= 0.8, rows
