"""What every benchmark script shares: the machine's description and writing its own section
of BENCHMARKS.md (other sections are left as they are)."""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mvd.hardware import cpu_model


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


def measured_or_saved(path: Path, render: bool, measure: Callable[[], dict[str, Any]]) -> Any:
    """The results at `path` (JSON) if `render`, else `measure()`'s, saved there first."""
    if render:
        return json.loads(path.read_text())
    r = measure()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(r, indent=2) + "\n")
    return r


def publish(markdown: str, section: str, write_md: bool, root: Path) -> None:
    """Print a benchmark's Markdown; with `write_md` also into BENCHMARKS.md's `section`."""
    print(markdown)
    if write_md:
        write_section(root / "BENCHMARKS.md", section, markdown)
