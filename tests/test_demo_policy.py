"""The policy `make demo` opens with (demo/smoke-mvd, issue 30): it loads with this code and,
trained on both cameras of the smoke task, succeeds on both and on each camera alone (offline
evaluation, 20 deterministic episodes per camera set). A change that breaks loading it, or its
behaviour, fails here: export a new one (`make demo` says how it was made: its README)."""

from __future__ import annotations

from pathlib import Path

from cluster_helpers import cli_here

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "demo" / "smoke-mvd"


def test_the_shipped_policy_succeeds_on_every_camera_set(tmp_path: Path) -> None:
    assert sum(p.stat().st_size for p in DEMO.iterdir()) < 20 * 2**20  # the bound
    out = tmp_path / "eval.csv"
    r = cli_here(
        "evaluate",
        "--checkpoint",
        str(DEMO),
        "--cameras",
        "all",
        "--cameras",
        "each",
        "--episodes",
        "20",
        "--seed",
        "7",
        "--csv",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    import csv

    with out.open() as f:
        rows = {row["camera_set"]: float(row["success_rate"]) for row in csv.DictReader(f)}
    assert set(rows) == {"all", "cam_a", "cam_b"}
    assert min(rows.values()) >= 0.8, rows
