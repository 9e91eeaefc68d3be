"""Helpers for tests that run real clusters: free ports, CSV rows, finding child processes."""

from __future__ import annotations

import csv
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

EXE = Path(sys.executable).with_name("mvd-cluster")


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


def start_up(runs: Path, run: str, *extra: str) -> tuple[subprocess.Popen[str], str]:
    """`mvd-cluster up` on the smoke preset on a free port; returns (process, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(EXE), "up", "--preset", "smoke", "--run", run, "--runs-dir", str(runs),
         "--listen", endpoint, "--no-live", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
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
