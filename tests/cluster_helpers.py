"""Helpers for tests that run real clusters: free ports, CSV rows, finding child processes, the
command line in this process."""

from __future__ import annotations

import contextlib
import csv
import io
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

EXE = Path(sys.executable).with_name("mvd-cluster")

QUICK = ("--set", "learner.updates_per_step=0.25")
"""For clusters that test processes rather than learning: a smoke run is learner-bound (about 75
env steps/s at the preset's one update per step, measured), at a quarter update per step its
actors run about 4x faster and a test's step budget passes in a quarter of the time."""


def cli_here(*args: str) -> subprocess.CompletedProcess[str]:
    """`mvd-cluster ARGS` in this process: the app the console script runs, with its exit status,
    stdout and stderr, as a subprocess would give them but without one (no interpreter and torch
    start: ~2 s of CPU each). For commands that stop before they start anything (help, usage
    errors, refusals) and for the offline ones that start no process, open no session and set
    no thread count (export, video, saliency, plot, evaluate --checkpoint). The console script
    itself runs in the tests that start clusters."""
    from deploy.cli import app

    out, err = io.StringIO(), io.StringIO()
    code: int
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            app(list(args), prog_name="mvd-cluster")
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return subprocess.CompletedProcess(["mvd-cluster", *args], code, out.getvalue(), err.getvalue())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def pids(pattern: str) -> list[int]:
    """Processes whose command line matches `pattern` (pgrep -f), this test excluded."""
    out = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def wait_for(cond: Callable[[], object], timeout: float, what: str, poll: float = 0.2) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def start_up(
    runs: Path, run: str, *extra: str, quick: bool = True, preset: str = "smoke"
) -> tuple[subprocess.Popen[str], str]:
    """`mvd-cluster up` on the smoke preset (or `preset`; `QUICK` unless not `quick`) on a free
    port: (process, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [
            str(EXE),
            "up",
            "--preset",
            preset,
            "--run",
            run,
            "--runs-dir",
            str(runs),
            "--listen",
            endpoint,
            "--no-live",
            *(QUICK if quick else ()),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return proc, endpoint


def finish(proc: subprocess.Popen[str], timeout: float) -> str:
    """Wait for `proc`; kill it (and fail) if it overruns. Returns its output."""
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
        raise AssertionError(f"cluster did not finish in {timeout:.0f} s:\n{out}") from None
    return out
