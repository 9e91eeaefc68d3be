"""`up` with `network.access_control` (the default): the run's credentials in its folder (mode
0600), every child and the joining commands authenticate with them, an anonymous client cannot
join; `--set network.access_control=false` opts out."""

from __future__ import annotations

import json
import signal
import stat
import subprocess
from pathlib import Path

import pytest
from cluster_helpers import EXE, rows, wait_for

from mvd.config import NetworkConfig
from protocol.session import open_transport


def acting_version(folder: Path) -> int:
    """The newest policy version the actors acted with, in progress.csv (0 before a row)."""
    table = rows(folder / "progress.csv")
    value = table[-1].get("acting_policy_version") if table else None
    return int(value) if value and value.isdigit() else 0


@pytest.mark.timeout(300)
def test_up_with_access_control_trains_joins_and_refuses_strangers(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    proc = subprocess.Popen(  # access control: the default; trains until Ctrl-C below
        [
            str(EXE),
            "up",
            "--run",
            "acl",
            "--runs-dir",
            str(runs),
            "--preset",
            "smoke",
            "--actors",
            "1",
            "--steps",
            "100000",
            "--evaluators",
            "all",
            "--log-every",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        folder = runs / "acl"
        wait_for(lambda: len(rows(folder / "progress.csv")) >= 2, 150, "the run's progress")
        access = folder / "access"
        assert stat.S_IMODE(access.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in access.iterdir())
        connect = tuple(json.loads((folder / "endpoints.json").read_text())["connect"])
        with pytest.raises(RuntimeError, match="cannot open"):  # no credentials: not admitted
            open_transport(NetworkConfig(connect=connect), "status", wait_s=0.0)
        status = subprocess.run(  # joins by name with the run's credentials
            [str(EXE), "status", "--run", "acl", "--runs-dir", str(runs)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert status.returncode == 0, status.stdout + status.stderr
        assert "learner" in status.stdout
        # the evaluator (a child with the run's credentials) was admitted: its results arrive
        wait_for(lambda: rows(folder / "eval.csv"), 120, "an evaluation")
        # and trained: the actor acts with weights the learner sent (the first evaluation can
        # come before that on a loaded machine)
        wait_for(lambda: acting_version(folder) > 1, 120, "the actor to act with new weights")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130, out  # stopped by Ctrl-C before its budget, cleanly
    assert "exited with status" not in out  # no child refused or crashed on the way
    last = rows(folder / "progress.csv")[-1]
    assert int(last["updates"]) > 0 and int(last["acting_policy_version"]) > 1  # trained
