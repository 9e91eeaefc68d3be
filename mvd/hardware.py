"""What machine this is, without importing torch (the study and the supervisor need it, and
neither loads torch): the CPU's model name, family and vector units. What torch computes on it
is `mvd.kernels`."""

from __future__ import annotations

import platform
from collections.abc import Iterable

UNITS = (
    ("amx_bf16", "AMX-BF16"),
    ("avx512_bf16", "AVX512-BF16"),
    ("avx512f", "AVX-512"),
    ("avx2", "AVX2"),
)
"""/proc/cpuinfo flags that set the update's pace and precision, and how `cpu_model` names
them (the widest first)."""


def describe_cpu(lines: Iterable[str]) -> str:
    """ "AMD EPYC (family 25; AVX2)" from /proc/cpuinfo's lines: the model name, which a cloud
    gives different CPUs alike (a Zen 3 and a Zen 5 both "AMD EPYC": 0.85 against 0.40 s per
    study update, BENCHMARKS.md), with the family and the vector units that tell them apart."""
    fields: dict[str, str] = {}
    for ln in lines:
        key, sep, value = ln.partition(":")
        if not sep:
            if fields:  # the first processor's block is enough
                break
            continue
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or "unknown CPU"
    flags = set(fields.get("flags", "").split())
    units = [label for flag, label in UNITS if flag in flags]
    details = [f"family {fields['cpu family']}"] if fields.get("cpu family") else []
    if units:
        details.append(", ".join(units))
    return f"{name} ({'; '.join(details)})" if details else name


def cpu_model() -> str:
    """The CPU as `describe_cpu` names it (speed and, through `agent.precision='auto'`,
    numerics depend on it): recorded with every study slice, the pace cache and the
    benchmarks' machine line."""
    try:
        with open("/proc/cpuinfo") as fh:
            return describe_cpu(fh)
    except OSError:
        return platform.processor() or "unknown CPU"
