"""Children die with their supervisor, SIGKILL included (issue 17): no orphan trains on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from cluster_helpers import EXE, pids, rows, wait_for


def test_a_child_dies_with_the_parent_named_in_its_environment(tmp_path: Path) -> None:
    marker = tmp_path / "child.pid"
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"""
import os, subprocess, sys, time
child = subprocess.Popen(
    [sys.executable, "-c",
     "import os, time; from runtime.process import die_with_parent; die_with_parent(); "
     "open({str(marker)!r}, 'w').write(str(os.getpid())); time.sleep(60)"],
    env={{**os.environ, "MVD_PARENT_PID": str(os.getpid())}},
)
time.sleep(60)
""",
        ],
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        wait_for(lambda: marker.exists() and marker.read_text(), 30, "the child's pid")
        child = int(marker.read_text())
        parent.kill()  # SIGKILL: no handler of the parent runs
        parent.wait(timeout=10)
        wait_for(lambda: not Path(f"/proc/{child}").exists() or _zombie(child), 10, "child exit")
    finally:
        if parent.poll() is None:
            parent.kill()
        if marker.exists():
            with_pid = int(marker.read_text() or 0)
            if with_pid and Path(f"/proc/{with_pid}").exists():
                os.kill(with_pid, signal.SIGKILL)


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


@pytest.mark.timeout(200)
def test_killing_up_with_sigkill_stops_its_children(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    up = subprocess.Popen(
        [
            str(EXE),
            "up",
            "--run",
            "orphan",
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
            "--no-live",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    config = str(runs / "orphan" / "config.json")
    try:
        wait_for(lambda: len(rows(runs / "orphan" / "progress.csv")) >= 1, 120, "progress")
        # the supervisor starts the actor and evaluators once it sees the learner's token,
        # which may be after the learner's first progress row
        wait_for(lambda: len(pids(config)) >= 3, 60, "the learner, actor and evaluator")
        up.kill()
        up.wait(timeout=10)
        wait_for(lambda: not pids(config), 60, "every child of the killed supervisor to exit")
    finally:
        if up.poll() is None:
            up.kill()
        for pid in pids(config):
            os.kill(pid, signal.SIGKILL)
