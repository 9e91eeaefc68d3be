"""Processes a test starts (`Procs`) and two "hosts" made of network namespaces joined by a veth
pair (`Hosts`), for the multi-host and partition tests; their fixtures are in conftest.py.
Every process is stopped by pid and every namespace deleted afterwards."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

PY = sys.executable
A_IP, B_IP = "10.213.0.1", "10.213.0.2"  # the test's own addresses, inside its namespaces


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


class Hosts:
    """Two network namespaces joined by a veth pair: host A at A_IP, host B at B_IP."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.a, self.b = f"mvdt{tag}a", f"mvdt{tag}b"

    def run(self, *cmd: str) -> None:
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=20)

    def create(self) -> None:
        self.run("ip", "netns", "add", self.a)
        self.run("ip", "netns", "add", self.b)
        self.run("ip", "-n", self.a, "link", "add", "vA", "type", "veth", "peer", "name", "vB",
                 "netns", self.b)  # fmt: skip
        self.run("ip", "-n", self.a, "addr", "add", f"{A_IP}/24", "dev", "vA")
        self.run("ip", "-n", self.b, "addr", "add", f"{B_IP}/24", "dev", "vB")
        for ns, dev in ((self.a, "vA"), (self.b, "vB")):
            self.run("ip", "-n", ns, "link", "set", "lo", "up")
            self.run("ip", "-n", ns, "link", "set", dev, "up")

    def link(self, up: bool) -> None:
        """Cut (or restore) the veth pair between the hosts: a partition as a switch makes one."""
        state = "up" if up else "down"
        for ns, dev in ((self.a, "vA"), (self.b, "vB")):
            self.run("ip", "-n", ns, "link", "set", dev, state)

    def on(self, ns: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", ns)

    def destroy(self) -> None:
        for ns in (self.a, self.b):
            out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            for pid in out.stdout.split():  # only what this test started can be in there
                with contextlib.suppress(ProcessLookupError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def reach(self, ns: str, host: str, port: int) -> bool:
        """Whether a TCP connection from namespace `ns` to host:port is accepted."""
        code = f"import socket; socket.create_connection(({host!r}, {port}), 3).close()"
        r = subprocess.run([*self.on(ns), PY, "-c", code], capture_output=True, timeout=20)
        return r.returncode == 0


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
