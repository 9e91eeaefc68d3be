"""What happened to one run of a study or a sweep: its status and its slices, one per `up` (or
`serial`) it was given. A study keeps a record per trajectory in study.json over many slices; a
sweep writes a record per run into each invocation's file under sweeps/."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any


def now_iso() -> str:
    return dt.datetime.now().astimezone().isoformat(timespec="seconds")


def seconds_between(start: str, end: str) -> float:
    return (dt.datetime.fromisoformat(end) - dt.datetime.fromisoformat(start)).total_seconds()


@dataclass
class RunRecord:
    run_id: str
    method: str
    seed: int
    task: str = ""
    """The preset a sweep ran it on ("" in a study: the study's preset)."""
    status: str = "pending"
    """Study: pending, running, stopped, waiting, held, done, failed. Sweep: pending, running,
    done, skipped, failed, interrupted."""
    steps: int = 0
    target: int = 0
    finished_at: int = 0
    code_version: str | None = None
    """code_version() the run's current trajectory was trained under (None: not started)."""
    slices: list[dict[str, Any]] = field(default_factory=list)
    """One per process given to the run: start, end (ISO times), log, exit, outcome; a study's
    also commit, code_version, steps_from/to, precision; a sweep's the command."""
    restarts: list[dict[str, Any]] = field(default_factory=list)
    """Trajectories dropped by --restart (time, steps, code_version, folder moved to)."""
    lost: list[dict[str, Any]] = field(default_factory=list)
    """Trajectories lost with the state directory (time, steps): started over from zero."""
    carried: list[dict[str, Any]] = field(default_factory=list)
    """Resumes from the study's carry after the state directory was lost (time, steps: where
    the state last had it, carried: the carry's env steps it went on from)."""
    note: str = ""

    @property
    def wall_s(self) -> float:
        return sum(seconds_between(s["start"], s["end"]) for s in self.slices if s.get("end"))

    @property
    def exit(self) -> int | None:
        """The exit status of the newest slice (None: none ended)."""
        return self.slices[-1].get("exit") if self.slices else None

    def reset(self) -> None:
        """The trajectory starts over from zero (slices go with it)."""
        self.steps = self.finished_at = 0
        self.code_version = None
        self.slices = []


__all__ = ["RunRecord", "now_iso", "seconds_between"]
