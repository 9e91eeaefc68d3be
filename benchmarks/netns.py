"""Two "hosts" made of network namespaces joined by a veth pair, for the multi-host and
partition tests (tests/netns_helpers.py) and the two-host chaos schedule (benchmarks/chaos.py).
Needs root and iproute2; every process inside is killed and both namespaces deleted by
`destroy`."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys

PY = sys.executable
A_IP, B_IP = "10.213.0.1", "10.213.0.2"  # the hosts' own addresses, inside their namespaces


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
        self.run(
            "ip",
            "-n",
            self.a,
            "link",
            "add",
            "vA",
            "type",
            "veth",
            "peer",
            "name",
            "vB",
            "netns",
            self.b,
        )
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
