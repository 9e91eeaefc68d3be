"""A run whose checkpoints are all unreadable is not silently started over (issue 17): `up`
stops with one line that names `--fresh`; `up --fresh` starts it over, the bad files kept."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from cluster_helpers import EXE, QUICK


def up(runs: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(EXE), "up", "--run", "f", "--runs-dir", str(runs), "--actors", "1", "--no-live",
         *extra],
        capture_output=True, text=True, timeout=200,
    )  # fmt: skip


@pytest.mark.timeout(420)
def test_unreadable_checkpoints_refuse_a_restart_until_fresh(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    first = up(runs, "--preset", "smoke", "--steps", "300", "--evaluators", "none", *QUICK)
    assert first.returncode == 0, first.stdout + first.stderr
    ckpts = sorted((runs / "f" / "checkpoints").glob("*.pt"))
    assert ckpts
    for p in ckpts:
        p.write_bytes(b"not a checkpoint")
    refused = up(runs, "--steps", "600")
    out = refused.stdout + refused.stderr
    assert refused.returncode == 2, out
    assert "--fresh" in out and "none reads" in out, out
    assert list((runs / "f" / "checkpoints").glob("*.corrupt"))  # kept aside, not deleted
    fresh = up(runs, "--steps", "600", "--fresh")
    assert fresh.returncode == 0, fresh.stdout + fresh.stderr
    assert list((runs / "f" / "checkpoints").glob("*.corrupt"))
    assert list((runs / "f" / "checkpoints").glob("*.pt"))  # the new run's
