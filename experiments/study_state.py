"""The state of a study outside the work tree: `<state-dir>/study.json` and the run folders.

The design in full: docs/design/experiments.study_state.md.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiments.records import RunRecord, now_iso
from experiments.study import RunView, Study, entries, plan, target_steps
from mvd.runlog import write_json
from runtime.locks import lock_holder

STATE_FILE = "study.json"
ROOT = Path(__file__).resolve().parents[1]
"""The checkout the code runs from (its commit is recorded with every slice)."""


def default_state_dir(name: str) -> Path:
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "mvd-cluster" / "studies" / name


def default_results_dir(study: Study) -> Path:
    """results/<name>/ of the repo that holds the study file (studies/x.toml -> results/x/)."""
    folder = study.path.resolve().parent
    root = folder.parent if folder.name == "studies" else folder
    return root / "results" / study.name


@dataclass
class StudyState:
    name: str
    study_file: str
    created: str = field(default_factory=now_iso)
    runs: dict[str, RunRecord] = field(default_factory=dict)
    extension: dict[str, Any] | None = None
    """The extension decision: {"extend", "successes", "decided", "measure", "below"}."""
    slices: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def extend(self) -> bool | None:
        return None if self.extension is None else bool(self.extension["extend"])

    def views(self) -> dict[str, RunView]:
        return {k: RunView(r.finished_at, r.steps) for k, r in self.runs.items()}

    def note(self, what: str) -> None:
        self.events.append({"time": now_iso(), "what": what})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StudyState:
        known = {f.name for f in dataclasses.fields(RunRecord)}
        runs = {
            k: RunRecord(**{a: b for a, b in v.items() if a in known})
            for k, v in data.get("runs", {}).items()
        }
        return cls(
            name=data["name"],
            study_file=data.get("study_file", ""),
            created=data.get("created", now_iso()),
            runs=runs,
            extension=data.get("extension"),
            slices=list(data.get("slices", [])),
            events=list(data.get("events", [])),
        )

    def save(self, state_dir: Path) -> None:
        write_json(state_dir / STATE_FILE, self.to_dict())


def load_state(folder: Path) -> StudyState | None:
    """The state in `folder` (a state dir, or results/<name>/ holding its copy), or None."""
    path = folder / STATE_FILE
    if not path.is_file():
        return None
    return StudyState.from_dict(json.loads(path.read_text()))


def new_state(
    study: Study,
    snapshot: StudyState | None,
    carried: Mapping[str, tuple[int, str]] | None = None,
) -> StudyState:
    """A state for a missing state directory; from `snapshot` (results/<name>/study.json) when
    there is one: finished runs stay finished, those in `carried` (run -> (env steps, code
    version): restored from the study's carry, experiments/study_carry.py) go on from there
    (recorded in `carried`), the other unfinished ones start over (recorded in `lost`)."""
    carried = carried or {}
    state = StudyState(name=study.name, study_file=str(study.path))
    if snapshot is None or not snapshot.slices:  # a report written before any slice
        return sync_runs(state, study)
    state.extension = snapshot.extension
    state.slices = snapshot.slices
    state.events = snapshot.events
    kept, restarted, went_on = [], [], []
    for rid, old in snapshot.runs.items():
        rec = dataclasses.replace(
            old, slices=list(old.slices), lost=list(old.lost), carried=list(old.carried)
        )
        if rec.finished_at > 0:
            kept.append(rid)
        elif rid in carried:
            steps, version = carried[rid]
            went_on.append(f"{rid} ({rec.steps:,} -> {steps:,} steps)")
            rec.carried.append({"time": now_iso(), "steps": rec.steps, "carried": steps})
            rec.steps, rec.code_version = steps, version
        elif rec.steps > 0 or rec.slices:
            restarted.append(f"{rid} ({rec.steps:,} steps)")
            rec.lost.append(
                {
                    "time": now_iso(),
                    "steps": rec.steps,
                    "wall_s": rec.wall_s,
                    "code_version": rec.code_version,
                }
            )
            rec.reset()
        state.runs[rid] = rec
    state.note(
        f"state directory missing: continued from results/{study.name}/{STATE_FILE}; "
        f"{len(kept)} finished run(s) kept (results in results/), "
        + (f"restarted from zero: {', '.join(restarted)}" if restarted else "none restarted")
        + (f"; resumed from their carry: {', '.join(went_on)}" if went_on else "")
    )
    return sync_runs(state, study)


def sync_runs(state: StudyState, study: Study) -> StudyState:
    """A record for every run of the study; targets for the extension decision."""
    for e in entries(study):
        if e.run_id not in state.runs:
            state.runs[e.run_id] = RunRecord(e.run_id, e.method, e.seed)
    for rid, rec in state.runs.items():
        rec.target = target_steps(study, rid, state.extend)
    return state


def update_statuses(state: StudyState, study: Study, active: set[str], failed: set[str]) -> None:
    """Each record's status from the schedule: that of its first entry not done."""
    first: dict[str, str] = {}
    for e, status in plan(study, state.views(), state.extend, active):
        if status not in ("done", "skipped"):
            first.setdefault(e.run_id, status)
    ids = {e.run_id for e in entries(study)}
    for rid, rec in state.runs.items():
        if rid not in ids:  # a method or seed since taken out of the study file
            continue
        s = first.get(rid, "done")
        if s == "ready":
            s = "failed" if rid in failed else "stopped" if rec.steps > 0 else "pending"
        rec.status = s


def last_row(path: Path, tail_bytes: int = 16384) -> dict[str, str] | None:
    """The last row of a CSV (its header read from the first line), reading only its end."""
    try:
        with path.open("rb") as f:
            header = f.readline().decode().strip().split(",")
            size = f.seek(0, os.SEEK_END)
            f.seek(max(len(",".join(header)) + 1, size - tail_bytes))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        values = line.split(",")
        if len(values) == len(header) and values != header:
            return dict(zip(header, values, strict=True))
    return None


def read_steps(folder: Path) -> int:
    """Env steps the run's learner reached: the last progress.csv row (0 if none)."""
    row = last_row(folder / "progress.csv")
    try:
        return int(float(row["env_steps"])) if row else 0
    except (KeyError, ValueError):
        return 0


def has_checkpoint(folder: Path) -> bool:
    """A learner checkpoint in the run folder (mvd/checkpoint.py names; not imported here:
    it imports torch, which the study process does not need)."""
    return any((folder / "checkpoints").glob("learner-*.pt"))


def slice_running(state_dir: Path) -> bool:
    """Whether a `study run` holds the state directory's lock (experiments/study_run.py
    `state_lock`) now: then the statuses in its state are live."""
    return lock_holder(state_dir / "lock") is not None


def git_info(root: Path = ROOT) -> tuple[str, bool]:
    """(HEAD commit, dirty: tracked files differ from it) of the code's checkout."""
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=20,
        )
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown", False
    if head.returncode != 0:
        return "unknown", False
    return head.stdout.strip(), bool(status.stdout.strip())


__all__ = [
    "STATE_FILE",
    "StudyState",
    "default_results_dir",
    "default_state_dir",
    "git_info",
    "has_checkpoint",
    "last_row",
    "load_state",
    "new_state",
    "read_steps",
    "slice_running",
    "sync_runs",
    "update_statuses",
]
