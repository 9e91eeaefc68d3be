"""Does a study fit this machine? Its `[requires] max_run_hours` against a measured pace. And
how fast its runs have gone here: env steps per second from their progress.csv, which the
schedule's backfill and the projection of what is left use (`MeasuredPaces`).

The design in full: docs/design/experiments.study_pace.md.
"""

from __future__ import annotations

import csv
import itertools
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from deploy.cost import measure_update
from experiments.study import Entry, RunView, SecondsLeft, Study, entries, project, run_config
from experiments.study_state import StudyState
from mvd.config import ConfigError, RunConfig, load_config_file, train_cameras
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


GAP_S = 120.0
"""Rows further apart than this are a pause (between slices, a restart), not training time: a
training learner writes a row every few seconds."""
MIN_TRAINING_S = 1800.0
"""A run's pace counts once it has trained this long (the first minutes are init steps)."""

PaceKey = tuple[str, int, int, int]
"""(agent.method, cameras trained on, learner threads, image size): runs alike in these update
alike."""


def pace_key(cfg: RunConfig) -> PaceKey:
    return (cfg.agent.method, len(train_cameras(cfg)), cfg.agent.threads, cfg.env.image_size)


def training_pace(progress: Path) -> float | None:
    """Env steps per second of a run over its training: progress.csv rows with updates, spans
    without a gap over `GAP_S` (a slice's pause is not counted); None under `MIN_TRAINING_S`."""
    try:
        with progress.open(newline="") as f:
            rows = [
                (float(r["time"]), float(r["env_steps"]))
                for r in csv.DictReader(f)
                if float(r.get("updates") or 0) > 0
            ]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    seconds = steps = 0.0
    for (t0, s0), (t1, s1) in itertools.pairwise(rows):
        if 0 < t1 - t0 <= GAP_S and s1 >= s0:
            seconds += t1 - t0
            steps += s1 - s0
    if seconds < MIN_TRAINING_S or steps <= 0:
        return None
    return steps / seconds


def _folder_key(folder: Path) -> PaceKey | None:
    try:
        return pace_key(RunConfig.from_dict(load_config_file(folder / "config.json")))
    except (OSError, ValueError, KeyError, TypeError, ConfigError):
        return None


@dataclass(frozen=True)
class MeasuredPaces:
    """How fast the study's runs went: each run's own pace, and per `PaceKey` the slowest run's
    (a run not measured yet is projected at the pace of the slowest run like it)."""

    by_run: Mapping[str, tuple[PaceKey, float]]
    by_key: Mapping[PaceKey, float]

    @classmethod
    def of(cls, folders: Iterable[Path]) -> MeasuredPaces:
        """Paces from run folders (the first folder of each run name counts: list the state
        directory's before the report's copies)."""
        by_run: dict[str, tuple[PaceKey, float]] = {}
        for d in folders:
            if d.name in by_run:
                continue
            key, pace = _folder_key(d), training_pace(d / "progress.csv")
            if key is not None and pace is not None:
                by_run[d.name] = (key, pace)
        by_key: dict[PaceKey, float] = {}
        for key, pace in by_run.values():
            by_key[key] = min(pace, by_key.get(key, pace))
        return cls(by_run, by_key)

    def steps_per_s(self, run_id: str, key: PaceKey) -> float | None:
        own = self.by_run.get(run_id)
        if own is not None and own[0] == key:
            return own[1]
        return self.by_key.get(key)


def study_folders(study: Study, state_dir: Path, results_dir: Path) -> list[Path]:
    """The study's run folders: this machine's state first, then the report's copies, then the
    copies of earlier attempts (results/<study>/earlier/)."""
    out = [
        d
        for root in (state_dir / "runs", results_dir / "runs")
        for d in (root / rid for rid in study.run_ids())
        if d.is_dir()
    ]
    return out + sorted(d for d in (results_dir / "earlier").glob("*") if d.is_dir())


def pace_of(study: Study, paces: MeasuredPaces) -> Callable[[Entry], float | None]:
    """Entry -> env steps per second its run is projected to go (None: not measured)."""
    keys: dict[str, PaceKey] = {}

    def steps_per_s(e: Entry) -> float | None:
        if e.run_id not in keys:
            try:
                keys[e.run_id] = pace_key(run_config(study, e, runs_dir="runs"))
            except ConfigError:
                return None
        return paces.steps_per_s(e.run_id, keys[e.run_id])

    return steps_per_s


def seconds_left_of(
    study: Study, paces: MeasuredPaces, views: Mapping[str, RunView]
) -> SecondsLeft:
    """Entry -> projected seconds until its run reaches the entry's target, from the steps it
    has (`views`) at its measured pace."""
    pace = pace_of(study, paces)

    def left(e: Entry) -> float | None:
        v = pace(e)
        if v is None or v <= 0:
            return None
        return max(0, e.steps - views.get(e.run_id, RunView()).steps) / v

    return left


def projection_lines(study: Study, state: StudyState, paces: MeasuredPaces) -> list[str]:
    """What is left of the study in hours of this machine, played forward at the runs' measured
    paces (`project`): a summary line, then each run's projected span."""
    pr = project(study, state.views(), state.extend, pace_of(study, paces))
    if not pr.runs and not pr.unknown:
        return []
    how = "the paces its runs went here (env steps/s over their training)"
    if pr.assumed_extension:
        how += ", the undecided extension taken as decided on"
    head = f"study {study.name}: projected {pr.end_s / 3600:,.1f} h of this machine to the end"
    head += f", at {how}"
    if study.backfill:
        head += "; with backfill"
    if pr.unknown:
        names = ", ".join(e.run_id for e in pr.unknown)
        head = (
            f"study {study.name}: projected {pr.end_s / 3600:,.1f} h until {names}, which no "
            f"measured pace projects yet (no run like it has trained here for 30 min)"
        )
    out = [head]
    for r in sorted(pr.runs, key=lambda r: (r.start_s, r.end_s)):
        out.append(
            f"  {r.entry.run_id} -> {r.entry.steps:,} steps: from {r.start_s / 3600:,.1f} h "
            f"to {r.end_s / 3600:,.1f} h"
        )
    return out


__all__ = [
    "PACE_FILE",
    "MeasuredPaces",
    "Pace",
    "PaceKey",
    "fits_here",
    "pace_key",
    "pace_of",
    "projection_lines",
    "seconds_left_of",
    "slowest_method",
    "study_folders",
    "study_pace",
    "training_pace",
]
