"""Does a study fit this machine? Its `[requires] max_run_hours` against a measured pace. And
how fast its runs have gone here: env steps per second from their progress.csv, which the
schedule's backfill and the projection of what is left use (`MeasuredPaces`).

The design in full: docs/design/experiments.study_pace.md.
"""

from __future__ import annotations

import csv
import datetime as dt
import itertools
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


Window = tuple[float, float]
"""(start, end) in seconds since the epoch, as progress.csv's `time`."""


def training_pace(progress: Path, within: Sequence[Window] | None = None) -> float | None:
    """Env steps per second of a run over its training: progress.csv rows with updates, spans
    without a gap over `GAP_S` (a slice's pause is not counted); only rows inside `within` when
    given (one CPU's slices: `cpu_windows`); None under `MIN_TRAINING_S`."""
    rows = _training_rows(progress)
    return None if rows is None else _pace(rows, within)


def _training_rows(progress: Path) -> list[tuple[float, float]] | None:
    """(time, env_steps) of the progress.csv rows with updates; None when unreadable."""
    try:
        with progress.open(newline="") as f:
            return [
                (float(r["time"]), float(r["env_steps"]))
                for r in csv.DictReader(f)
                if float(r.get("updates") or 0) > 0
            ]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _pace(rows: list[tuple[float, float]], within: Sequence[Window] | None) -> float | None:
    if within is not None:
        rows = [r for r in rows if any(t0 <= r[0] <= t1 for t0, t1 in within)]
    seconds = steps = 0.0
    for (t0, s0), (t1, s1) in itertools.pairwise(rows):
        if 0 < t1 - t0 <= GAP_S and s1 >= s0:
            seconds += t1 - t0
            steps += s1 - s0
    if seconds < MIN_TRAINING_S or steps <= 0:
        return None
    return steps / seconds


def cpu_windows(slices: Iterable[Mapping[str, Any]], cpu: str) -> dict[str, list[Window]]:
    """Run id -> the spans of the study's slices (`StudyState.slices`) that ran it on `cpu`
    (`cpu_model()` as the slice recorded it; a slice still running ends at infinity)."""
    out: dict[str, list[Window]] = {}
    for s in slices:
        if s.get("cpu") != cpu or not s.get("start"):
            continue
        try:
            t0 = dt.datetime.fromisoformat(s["start"]).timestamp()
            t1 = dt.datetime.fromisoformat(s["end"]).timestamp() if s.get("end") else math.inf
        except (TypeError, ValueError):
            continue
        for rid in s.get("runs", ()):
            out.setdefault(str(rid), []).append((t0, t1))
    return out


def _folder_key(folder: Path) -> PaceKey | None:
    try:
        return pace_key(RunConfig.from_dict(load_config_file(folder / "config.json")))
    except (OSError, ValueError, KeyError, TypeError, ConfigError):
        return None


@dataclass(frozen=True)
class _Paces:
    by_run: Mapping[str, tuple[PaceKey, float]]
    by_key: Mapping[PaceKey, float]
    """The slowest run's pace per key."""

    @classmethod
    def of(cls, by_run: dict[str, tuple[PaceKey, float]]) -> _Paces:
        by_key: dict[PaceKey, float] = {}
        for key, pace in by_run.values():
            by_key[key] = min(pace, by_key.get(key, pace))
        return cls(by_run, by_key)

    def own(self, run_id: str, key: PaceKey) -> float | None:
        got = self.by_run.get(run_id)
        return got[1] if got is not None and got[0] == key else None


@dataclass(frozen=True)
class MeasuredPaces:
    """How fast the study's runs went: each run's own pace, and per `PaceKey` the slowest run's
    (a run not measured yet is projected at the pace of the slowest run like it). With a CPU
    (`of(..., cpu=...)`), the spans its slices ran on that CPU come first (`here`), the rest of
    the rows only where nothing like the run was measured on it (`anywhere`): a machine twice
    as fast is not projected at the old one's pace."""

    here: _Paces
    anywhere: _Paces
    cpu: str | None = None

    @classmethod
    def of(
        cls,
        folders: Iterable[Path],
        *,
        cpu: str | None = None,
        slices: Iterable[Mapping[str, Any]] = (),
    ) -> MeasuredPaces:
        """Paces from run folders (the first folder of each run name counts: list the state
        directory's before the report's copies); `cpu` and the study's `slices` to prefer the
        spans that ran on `cpu` (without: every row counts alike)."""
        windows = cpu_windows(slices, cpu) if cpu is not None else {}
        here: dict[str, tuple[PaceKey, float]] = {}
        anywhere: dict[str, tuple[PaceKey, float]] = {}
        seen: set[str] = set()
        for d in folders:
            if d.name in seen:
                continue
            seen.add(d.name)
            key = _folder_key(d)
            if key is None:
                continue
            rows = _training_rows(d / "progress.csv")
            if rows is None:
                continue
            pace = _pace(rows, None)
            if pace is not None:
                anywhere[d.name] = (key, pace)
            local = pace if cpu is None else _pace(rows, windows.get(d.name, ()))
            if local is not None:
                here[d.name] = (key, local)
        return cls(_Paces.of(here), _Paces.of(anywhere), cpu)

    def steps_per_s(self, run_id: str, key: PaceKey) -> float | None:
        return self.where(run_id, key)[0]

    def where(self, run_id: str, key: PaceKey) -> tuple[float | None, bool]:
        """(the pace a run is projected at, True when it was measured on this CPU)."""
        for layer, local in ((self.here, True), (self.anywhere, False)):
            pace = layer.own(run_id, key)
            if pace is None:
                pace = layer.by_key.get(key)
            if pace is not None:
                return pace, local
        return None, False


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


def measured_paces(
    study: Study, state: StudyState, state_dir: Path, results_dir: Path
) -> MeasuredPaces:
    """The study's paces, this CPU's spans first: what the runner, the dry run and the report
    project with."""
    folders = study_folders(study, state_dir, results_dir)
    return MeasuredPaces.of(folders, cpu=cpu_model(), slices=state.slices)


def _pace_lookup(
    study: Study, paces: MeasuredPaces
) -> Callable[[Entry], tuple[float | None, bool]]:
    keys: dict[str, PaceKey] = {}

    def where(e: Entry) -> tuple[float | None, bool]:
        if e.run_id not in keys:
            try:
                keys[e.run_id] = pace_key(run_config(study, e, runs_dir="runs"))
            except ConfigError:
                return None, False
        return paces.where(e.run_id, keys[e.run_id])

    return where


def pace_of(study: Study, paces: MeasuredPaces) -> Callable[[Entry], float | None]:
    """Entry -> env steps per second its run is projected to go (None: not measured)."""
    where = _pace_lookup(study, paces)
    return lambda e: where(e)[0]


def measured_elsewhere(study: Study, paces: MeasuredPaces, es: Iterable[Entry]) -> list[str]:
    """The run ids among `es` projected at a pace measured on another CPU than `paces.cpu`
    (nothing like them has trained on this one for `MIN_TRAINING_S` yet)."""
    if paces.cpu is None:
        return []
    where = _pace_lookup(study, paces)
    return [e.run_id for e in es if (w := where(e))[0] is not None and not w[1]]


def where_measured(study: Study, paces: MeasuredPaces, es: Sequence[Entry]) -> str:
    """Where the paces projecting `es` come from, for a sentence: "here", "on this CPU (M)",
    or the methods whose paces came from other CPUs."""
    if paces.cpu is None:
        return "here"
    other = measured_elsewhere(study, paces, es)
    if not other:
        return f"on this CPU ({paces.cpu})"
    if len(other) == len(es):
        return (
            f"on other CPUs than this one ({paces.cpu}: nothing like them has trained 30 min "
            "on it yet)"
        )
    methods = dict.fromkeys(e.method for e in es if e.run_id in other)
    return f"on this CPU ({paces.cpu}; {', '.join(methods)}: on other CPUs)"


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
    where = where_measured(study, paces, [r.entry for r in pr.runs])
    how = f"the env steps/s its runs went over their training {where}"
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
    "cpu_windows",
    "fits_here",
    "measured_elsewhere",
    "measured_paces",
    "pace_key",
    "pace_of",
    "projection_lines",
    "seconds_left_of",
    "slowest_method",
    "study_folders",
    "study_pace",
    "training_pace",
    "where_measured",
]
