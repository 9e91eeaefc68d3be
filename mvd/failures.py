"""Camera failures during an episode: a schedule of which cameras deliver frames at each step.

`parse_schedule("first_person@25-40,third_person_side@10")`, `"random:p=0.02,seed=3"`; the
config, the evaluator and the plots share it. The grammar in full: docs/design/mvd.failures.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

GRAMMAR = (
    "SCHEDULE is '' | EVENT[,EVENT...] | 'random:p=PROB[,r=PROB][,seed=INT]', "
    "EVENT is CAMERA[+CAMERA...]@STEP[-STEP] (e.g. 'first_person@25-40,cam_b@10' or "
    "'random:p=0.02,seed=3')"
)
_CAMERA = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
_EVENT = re.compile(r"(?P<cams>[^@]+)@(?P<start>\d+)(?:-(?P<end>\d+))?")
_PARAMS = ("p", "r", "seed")
MAX_STEP = 10**9


def _error(text: str, part: str, why: str) -> ValueError:
    return ValueError(f"fail schedule {text!r}: bad part {part!r}: {why}; grammar: {GRAMMAR}")


@dataclass(frozen=True)
class Outage:
    """`cameras` deliver no frames for decisions start..end-1 (end None: to the episode end)."""

    cameras: tuple[str, ...]
    start: int
    end: int | None = None

    def covers(self, t: int) -> bool:
        return self.start <= t and (self.end is None or t < self.end)

    def __str__(self) -> str:
        tail = "" if self.end is None else f"-{self.end}"
        return f"{'+'.join(self.cameras)}@{self.start}{tail}"


def _keep_last(avail: list[str], previous: Sequence[str]) -> list[str]:
    """Never remove the last camera: with none left, the first of the previous step's stays."""
    return avail if avail else [previous[0]]


@dataclass(frozen=True)
class FixedFailures:
    """Outages at named steps ("" = none: every camera delivers every step)."""

    outages: tuple[Outage, ...] = ()

    @property
    def text(self) -> str:
        """The canonical schedule string (what eval.csv and `EvalResult.fail_schedule` show)."""
        return ",".join(str(o) for o in self.outages)

    @property
    def named_cameras(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(c for o in self.outages for c in o.cameras))

    def timeline(
        self, cameras: Sequence[str], steps: int, episode: int = 0
    ) -> list[tuple[str, ...]]:
        """The delivering cameras (in `cameras` order) at each decision 0..steps-1."""
        del episode  # the same outages every episode
        out: list[tuple[str, ...]] = []
        previous: Sequence[str] = tuple(cameras)
        for t in range(steps):
            down = {c for o in self.outages if o.covers(t) for c in o.cameras}
            avail = _keep_last([c for c in cameras if c not in down], previous)
            out.append(tuple(avail))
            previous = avail
        return out


@dataclass(frozen=True)
class RandomFailures:
    """Each step each delivering camera fails with probability p, each failed one recovers
    with probability r (default p)."""

    p: float
    r: float
    seed: int = 0

    @property
    def text(self) -> str:
        return f"random:p={self.p:g},r={self.r:g},seed={self.seed}"

    @property
    def named_cameras(self) -> tuple[str, ...]:
        return ()

    def timeline(
        self, cameras: Sequence[str], steps: int, episode: int = 0
    ) -> list[tuple[str, ...]]:
        """The delivering cameras (in `cameras` order) at each decision 0..steps-1 of the
        episode `episode` (any int >= 0: the evaluator passes the episode's env seed)."""
        rng = np.random.default_rng([self.seed, episode])
        working = [True] * len(cameras)
        out: list[tuple[str, ...]] = []
        previous: Sequence[str] = tuple(cameras)
        for _ in range(steps):
            u = rng.random(len(cameras))  # one draw per camera and step: stable streams
            working = [(u[k] >= self.p) if w else (u[k] < self.r) for k, w in enumerate(working)]
            avail = _keep_last([c for c, w in zip(cameras, working, strict=True) if w], previous)
            working = [c in avail for c in cameras]
            out.append(tuple(avail))
            previous = avail
        return out


Schedule = FixedFailures | RandomFailures
NO_FAILURES = FixedFailures()


def _prob(text: str, part: str, value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise _error(text, part, f"{value!r} is not a number") from None
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise _error(text, part, f"a probability must be in [0, 1], got {value}")
    return v


def _parse_random(text: str, body: str) -> RandomFailures:
    values: dict[str, str] = {}
    for part in body.split(","):
        name, eq, value = part.partition("=")
        if not eq or name not in _PARAMS or not value:
            raise _error(text, part, f"expected one of {', '.join(k + '=' for k in _PARAMS)}")
        if name in values:
            raise _error(text, part, f"{name} given twice")
        values[name] = value
    if "p" not in values:
        raise _error(text, body, "a random schedule needs p= (the failure probability per step)")
    p = _prob(text, "p=" + values["p"], values["p"])
    r = _prob(text, "r=" + values["r"], values["r"]) if "r" in values else p
    seed_text = values.get("seed", "0")
    if not seed_text.isdigit():
        raise _error(text, "seed=" + seed_text, "seed must be an integer >= 0")
    return RandomFailures(p=p, r=r, seed=int(seed_text))


def _parse_event(text: str, part: str) -> Outage:
    m = _EVENT.fullmatch(part)
    if m is None:
        raise _error(text, part, "expected CAMERA@STEP or CAMERA@STEP-STEP")
    cams = m["cams"].split("+")
    for c in cams:
        if not _CAMERA.fullmatch(c):
            raise _error(text, part, f"{c!r} is not a camera name ([A-Za-z_][A-Za-z0-9_]*)")
    if len(set(cams)) != len(cams):
        raise _error(text, part, "a camera is named twice")
    start, end = int(m["start"]), None if m["end"] is None else int(m["end"])
    if max(start, end or 0) > MAX_STEP:
        raise _error(text, part, f"steps must be <= {MAX_STEP}")
    if end is not None and end <= start:
        raise _error(text, part, f"the recovery step {end} must come after the failure {start}")
    return Outage(tuple(cams), start, end)


def parse_schedule(text: str) -> Schedule:
    """The schedule of `text` (see the module docstring); ValueError naming the bad part."""
    if not isinstance(text, str):
        raise ValueError(f"fail schedule must be a str, got {type(text).__name__}; {GRAMMAR}")
    compact = "".join(text.split())
    if not compact:
        return NO_FAILURES
    if compact.startswith("random:"):
        return _parse_random(text, compact[len("random:") :])
    parts = compact.split(",")
    return FixedFailures(tuple(_parse_event(text, part) for part in parts))


def check_schedule_cameras(schedule: Schedule, known: Sequence[str]) -> None:
    """ValueError if the schedule names a camera that is not one of `known` (training cameras)."""
    unknown = [c for c in schedule.named_cameras if c not in known]
    if unknown:
        raise ValueError(
            f"fail schedule {schedule.text!r} names unknown camera(s) {unknown}; "
            f"the run's cameras are {', '.join(known)}"
        )


class CameraFeed:
    """One episode's observations as the cameras deliver them under a timeline.

    `observe(t, obs)` keeps only the cameras delivering at decision t (and "proprio"). Each
    camera's frame stack is rebuilt here from the env's newest frame (the last 3 channels):
    with no failure it equals the env's own stack; a camera that comes back starts again from
    copies of its first new frame, as at reset, since the frames it missed never arrived.
    Call `observe` once per decision, t = 0, 1, 2, ...
    """

    def __init__(self, timeline: Sequence[tuple[str, ...]]) -> None:
        if not timeline:
            raise ValueError("a camera feed needs a timeline of at least one step")
        self.timeline = list(timeline)
        self._stacks: dict[str, np.ndarray] = {}
        self._last_t = -1

    def cameras(self, t: int) -> tuple[str, ...]:
        """The cameras delivering at decision t (the last entry past the timeline's end)."""
        return self.timeline[min(t, len(self.timeline) - 1)]

    def observe(self, t: int, obs: Mapping[str, Any]) -> dict[str, Any]:
        if t != self._last_t + 1:
            raise ValueError(f"observe steps must be 0, 1, 2, ...: got {t} after {self._last_t}")
        previous = self.cameras(t - 1) if t > 0 else ()
        out: dict[str, Any] = {}
        for cam in self.cameras(t):
            stack = np.asarray(obs[cam])
            newest = stack[-3:]
            kept = self._stacks.get(cam)
            if cam in previous and kept is not None:
                kept = np.concatenate([kept[3:], newest])  # drop the oldest frame
            else:  # the episode's start, or the camera is back: copies of its first frame
                kept = np.tile(newest, (stack.shape[0] // 3, 1, 1))
            self._stacks[cam] = kept
            out[cam] = kept
        for cam in set(self._stacks) - set(out):
            del self._stacks[cam]
        if "proprio" in obs:
            out["proprio"] = obs["proprio"]
        self._last_t = t
        return out


__all__ = [
    "GRAMMAR",
    "NO_FAILURES",
    "CameraFeed",
    "FixedFailures",
    "Outage",
    "RandomFailures",
    "Schedule",
    "check_schedule_cameras",
    "parse_schedule",
]
