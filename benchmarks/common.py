"""What every benchmark script shares: the machine's description and writing its own section
of BENCHMARKS.md (other sections are left as they are)."""

from __future__ import annotations

import os
import platform
import socket
from pathlib import Path


def cpu_model() -> str:
    model = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return model


def machine(extra: str = "") -> str:
    """'2 cores, <model>, no GPU (load average at the end 1.0, ...)' plus `extra`."""
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    tail = f"; {extra}" if extra else ""
    return f"{os.cpu_count()} cores, {cpu_model()}, no GPU (load average at the end {load}){tail}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_section(path: Path, section: str, text: str) -> None:
    """Replace (or append) the `section` ("## ...") of BENCHMARKS.md with `text`."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    lines = old.splitlines()
    try:
        i = lines.index(section)
    except ValueError:
        new = old.rstrip("\n") + "\n\n" + text.rstrip("\n") + "\n"
    else:
        j = next((k for k in range(i + 1, len(lines)) if lines[k].startswith("## ")), len(lines))
        rest = lines[j:]
        new = "\n".join(
            [*lines[:i], *text.rstrip("\n").splitlines(), *([""] if rest else []), *rest]
        )
        new = new.rstrip("\n") + "\n"
    path.write_text(new)
