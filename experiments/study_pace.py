"""Does a study fit this machine? Its `[requires] max_run_hours` against a measured pace.

The design in full: docs/design/experiments.study_pace.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from deploy.cost import measure_update
from experiments.study import Study, entries, run_config
from mvd.config import RunConfig
from mvd.hardware import cpu_model

PACE_FILE = "pace.json"


@dataclass(frozen=True)
class Pace:
    method: str
    s_per_update: float
    run_hours: float
    """Update hours of one run of `method` at the study's step budget."""
    cpu: str
    cached: bool = False


def slowest_method(study: Study) -> str:
    """The run the projection is for: MVD (three encoders and a decoder) where the study has it,
    else VIB, else its first method."""
    for m in ("mvd", "vib"):
        if m in study.methods:
            return m
    return study.methods[0]


def _key(cfg: RunConfig, version: str) -> dict[str, object]:
    agent = cfg.agent
    return {
        "cpu": cpu_model(),
        "code_version": version,
        "image_size": cfg.env.image_size,
        "method": agent.method,
        "base": agent.base,
        "batch_size": agent.batch_size,
        "cameras": list(cfg.env.cameras),
        "threads": agent.threads,
        "precision": agent.precision,
    }


def study_pace(study: Study, state_dir: Path, version: str) -> Pace:
    """The measured (or this machine's cached) pace of the study's slowest run."""
    method = slowest_method(study)
    entry = next(e for e in entries(study) if e.method == method and not e.extension)
    cfg = run_config(study, entry, runs_dir=state_dir / "runs")
    key = _key(cfg, version)
    cache = state_dir / PACE_FILE
    cached = None
    if cache.is_file():
        try:
            data = json.loads(cache.read_text())
            cached = float(data["s_per_update"]) if data.get("key") == key else None
        except (ValueError, KeyError, TypeError):
            cached = None
    s = cached if cached is not None else measure_update(cfg, state_dir)
    if cached is None:
        state_dir.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"key": key, "s_per_update": s}, indent=1) + "\n")
    hours = study.steps * cfg.learner.updates_per_step * s / 3600.0
    return Pace(method, s, hours, str(key["cpu"]), cached=cached is not None)


def fits_here(study: Study, state_dir: Path, version: str) -> tuple[bool, str]:
    """(the study may run on this machine, the line that says why)."""
    if study.max_run_hours is None:
        return True, f"study {study.name}: no pace requirement"
    p = study_pace(study, state_dir, version)
    how = "cached" if p.cached else "measured"
    line = (
        f"study {study.name}: a {p.method} run's updates project {p.run_hours:,.1f} h on this "
        f"CPU ({p.cpu}: {p.s_per_update:.2f} s per update, {how}; limit "
        f"{study.max_run_hours:g} h, [requires] max_run_hours)"
    )
    return p.run_hours <= study.max_run_hours, line


__all__ = ["PACE_FILE", "Pace", "fits_here", "slowest_method", "study_pace"]
