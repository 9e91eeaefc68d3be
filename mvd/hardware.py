"""What machine this is, without importing torch (the study and the supervisor need it, and
neither loads torch): the CPU's model name. What torch computes on it is `mvd.kernels`."""

from __future__ import annotations

import platform


def cpu_model() -> str:
    """The CPU's model name (speed and, through `agent.precision='auto'`, numerics depend on
    it): recorded with every study slice, the pace cache and the benchmarks' machine line."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"
