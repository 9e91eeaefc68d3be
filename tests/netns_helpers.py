"""Processes a test starts (`Procs`) and two "hosts" made of network namespaces joined by a veth
pair (`Hosts`), for the multi-host and partition tests; their fixtures are in conftest.py.
Every process is stopped by pid and every namespace deleted afterwards."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.netns import A_IP, B_IP, PY, Hosts  # noqa: E402

__all__ = ["A_IP", "B_IP", "PY", "Hosts", "Procs", "make_hosts"]


class Procs:
    """Processes started by one test, stopped (SIGTERM, then SIGKILL) by pid at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[tuple[subprocess.Popen[bytes], Path]] = []

    def start(
        self, name: str, argv: list[str], *, cwd: Path | None = None
    ) -> subprocess.Popen[bytes]:
        log = self.folder / f"{name}.out"
        with log.open("wb") as out:
            p = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=cwd)
        self.started.append((p, log))
        return p

    def output(self, p: subprocess.Popen[bytes]) -> str:
        log = next(log for q, log in self.started if q is p)
        return log.read_text(errors="replace")

    def stop_all(self) -> None:
        for p, _ in self.started:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p, _ in self.started:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def make_hosts() -> Iterator[Hosts]:
    """Two fresh namespaces (skips where they cannot be made), deleted afterwards."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    h = Hosts()
    try:
        h.create()
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as e:
        h.destroy()
        err = getattr(e, "stderr", "") or ""
        pytest.skip(f"cannot make network namespaces with ip netns: {err.strip() or e}")
    try:
        yield h
    finally:
        h.destroy()
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert h.a not in left and h.b not in left
