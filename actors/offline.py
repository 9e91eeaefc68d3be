"""A trained policy without a cluster: export it, evaluate it, film it. No Zenoh, no learner.

The design in full: docs/design/actors.offline.md.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from actors.evaluator import EVAL_SEED_OFFSET, Evaluator, eval_row
from actors.policy_server import LoadedPolicy, best_policy_file, load_policy
from actors.video import VideoInfo
from mvd.config import camera_set_name, decisions_per_episode, train_cameras
from mvd.export import Dtype, Provenance, code_commit, write_policy_dir
from mvd.runlog import EVAL_COLUMNS, CsvLog
from protocol.messages import EvalResult

log = logging.getLogger("mvd.offline")
OFFLINE_COLUMNS = (*EVAL_COLUMNS, "seed", "source", "actions")
"""eval.csv's columns, the first env seed, the policy's source path and its actions
("deterministic", as the live evaluators, or "sampled")."""


def run_folder_of(loaded: LoadedPolicy) -> Path | None:
    """The run folder a checkpoint or best-policy file lies in (None for an exported folder or
    a file outside a run folder)."""
    if loaded.path is None or loaded.path.is_dir():
        return None
    folder = loaded.path.parent
    if folder.name == "checkpoints":
        folder = folder.parent
    return folder if (folder / "config.json").is_file() else None


def export_policy(
    source: Path, out: Path, *, last: bool = False, dtype: Dtype = "float32"
) -> tuple[LoadedPolicy, list[str]]:
    """Export the policy of `source` (a run folder: its best policy, or with `last` its newest
    checkpoint; a checkpoint or best-policy file; an exported folder) into `out`. Returns the
    loaded policy and notes for the user (what was chosen and why)."""
    notes: list[str] = []
    loaded = load_policy(source, best=not last)
    if source.is_dir() and not last and best_policy_file(source) is None:
        notes.append(
            f"{source} has no best policy (checkpoints/best-policy.safetensors, kept by the "
            "all-camera evaluator): exported the newest checkpoint"
        )
    folder = run_folder_of(loaded)
    rows = CsvLog(folder / "eval.csv", EVAL_COLUMNS).read() if folder else []
    prov = loaded.provenance or Provenance(
        "checkpoint", loaded.cfg.run_id, loaded.version, 0, path=str(loaded.path or "")
    )
    d = prov.to_dict()
    d["commit"] = code_commit() or prov.commit
    prov = Provenance.from_dict(d)
    write_policy_dir(
        out,
        loaded.policy.tensors(),
        loaded.cfg,
        loaded.policy.spec,
        prov,
        dtype=dtype,
        eval_rows=rows,
    )
    return loaded, notes


def _evaluator(
    loaded: LoadedPolicy,
    cameras: tuple[str, ...],
    fail: str | None,
    onlookers: tuple[str, ...] = (),
) -> Evaluator:
    cams = train_cameras(loaded.cfg)
    name = f"offline-{camera_set_name(cameras, cams)}"
    ev = Evaluator(
        loaded.cfg, cameras, name=name, fail_schedule=fail, artefacts=False, onlookers=onlookers
    )
    ev.policy.load_tensors(loaded.policy.tensors())
    ev.policy_version = loaded.version
    return ev


def default_seed(loaded: LoadedPolicy) -> int:
    """The live evaluator's first evaluation's env seeds."""
    return loaded.cfg.seed + EVAL_SEED_OFFSET


@dataclass
class SetProgress:
    """One camera set's episodes so far in `evaluate_offline` (what a live table shows)."""

    camera_set: str
    episodes: int
    """How many it plays."""
    returns: list[float] = field(default_factory=list)
    final_success: list[bool] = field(default_factory=list)
    any_success: list[bool] = field(default_factory=list)
    wall_s: float = 0.0
    """Seconds since its first episode began (0: not begun)."""
    started: float | None = None
    """time.monotonic() when its first episode began."""

    @property
    def done(self) -> int:
        return len(self.returns)

    @property
    def success_rate(self) -> float | None:
        """Final-step success over the episodes so far (None before the first)."""
        return sum(self.final_success) / self.done if self.done else None

    @property
    def any_success_rate(self) -> float | None:
        return sum(self.any_success) / self.done if self.done else None

    @property
    def mean_return(self) -> float | None:
        return sum(self.returns) / self.done if self.done else None

    def add(self, ret: float, final: bool, anyst: bool) -> None:
        self.returns.append(ret)
        self.final_success.append(final)
        self.any_success.append(anyst)
        self.wall_s = time.monotonic() - (self.started or time.monotonic())


def _recorder(
    prog: SetProgress,
    progress: list[SetProgress],
    on_progress: Callable[[list[SetProgress]], None] | None,
) -> Callable[[float, bool, bool], None]:
    def episode_done(ret: float, final: bool, anyst: bool) -> None:
        prog.add(ret, final, anyst)
        if on_progress is not None:
            on_progress(progress)

    return episode_done


class _ProbeDoneError(Exception):
    """Ends a probe's episode once its decisions are timed."""


@dataclass(frozen=True)
class OfflineCost:
    """What `evaluate_offline` will cost, from a short probe on this machine."""

    decisions: int
    """Policy decisions in all (every set's episodes at their full length)."""
    images: int
    """Camera images the policy is given: one per camera of its set per decision."""
    seconds: float
    """Projected wall time at most (episodes that end early take less)."""
    image_s: float
    """Seconds per camera image, its env step and decision included (the probe's)."""
    probed: int
    """Decisions timed by the probe."""


def offline_cost(
    loaded: LoadedPolicy,
    camera_sets: Sequence[tuple[str, ...]],
    episodes: int,
    *,
    fail_schedule: str | None = None,
    probe_decisions: int = 3,
) -> OfflineCost:
    """Time `probe_decisions` decisions (after one untimed, which warms the policy up) and the
    env's construction on the set with the most cameras, then scale by camera images: a set's
    decision costs its share of the probe's (rendering is most of it for the simulators), an
    episode's reset one decision more, each set one construction. ~1 s for Panda Reach."""
    decisions = decisions_per_episode(loaded.cfg)
    probe = max(camera_sets, key=len)
    t0 = time.monotonic()
    ev = _evaluator(loaded, probe, fail_schedule)
    make_s = time.monotonic() - t0
    marks: list[float] = []

    def mark() -> None:
        marks.append(time.monotonic())
        if len(marks) > probe_decisions or len(marks) >= decisions:
            raise _ProbeDoneError

    try:
        ev.play(1, default_seed(loaded), on_step=mark)
    except _ProbeDoneError:
        pass
    finally:
        ev.close()
    timed = len(marks) - 1
    step_s = (marks[-1] - marks[0]) / timed if timed > 0 else 0.0
    image_s = step_s / len(probe)
    seconds = sum(make_s + episodes * (decisions + 1) * image_s * len(c) for c in camera_sets)
    images = sum(len(c) for c in camera_sets) * episodes * decisions
    return OfflineCost(
        len(camera_sets) * episodes * decisions, images, seconds, image_s, max(timed, 0)
    )


def evaluate_offline(
    loaded: LoadedPolicy,
    camera_sets: Sequence[tuple[str, ...]],
    *,
    episodes: int | None = None,
    seed: int | None = None,
    fail_schedule: str | None = None,
    csv: Path | None = None,
    on_progress: Callable[[list[SetProgress]], None] | None = None,
    deterministic: bool = True,
) -> list[EvalResult]:
    """Evaluate `loaded` on each camera set: `episodes` (default the run's eval_episodes)
    deterministic episodes from env seed `seed` on; rows appended to `csv` when given.
    `fail_schedule` None: the run's own. `on_progress(every set's progress)` when a set begins
    and after each episode. `deterministic=False`: sampled actions (`Evaluator.play`)."""
    n = episodes or loaded.cfg.evaluator.eval_episodes
    base = default_seed(loaded) if seed is None else seed
    env_step = loaded.provenance.env_steps if loaded.provenance else 0
    out = CsvLog(csv, OFFLINE_COLUMNS) if csv else None
    cams = train_cameras(loaded.cfg)
    progress = [SetProgress(camera_set_name(c, cams), n) for c in camera_sets]
    results = []
    for cameras, prog in zip(camera_sets, progress, strict=True):
        ev = _evaluator(loaded, cameras, fail_schedule)
        try:
            t0 = prog.started = time.monotonic()
            if on_progress is not None:
                on_progress(progress)
            played = ev.play(
                n,
                base,
                on_episode=_recorder(prog, progress, on_progress),
                deterministic=deterministic,
            )
            r = ev.result(played, env_step, time.monotonic() - t0)
        finally:
            ev.close()
        results.append(r)
        if out is not None:
            out.append(
                {
                    **eval_row(r),
                    "seed": base,
                    "source": str(loaded.path or ""),
                    "actions": "deterministic" if deterministic else "sampled",
                }
            )
    return results


def render_video(
    loaded: LoadedPolicy,
    cameras: tuple[str, ...],
    out: Path,
    *,
    seed: int | None = None,
    fail_schedule: str | None = None,
    onlookers: tuple[str, ...] = (),
) -> tuple[VideoInfo, EvalResult]:
    """One episode of `loaded` on `cameras` (env seed `seed`) as an MP4 at `out`, drawn as the
    evaluators draw theirs (actors/video.py); `onlookers`: other cameras of the task drawn
    beside them for the viewer, never given to the policy."""
    base = default_seed(loaded) if seed is None else seed
    env_step = loaded.provenance.env_steps if loaded.provenance else None
    ev = _evaluator(loaded, cameras, fail_schedule, onlookers)
    try:
        t0 = time.monotonic()
        played = ev.play(1, base, record=True, env_step=env_step)
        result = ev.result(played, env_step or 0, time.monotonic() - t0)
    finally:
        ev.close()
    assert played.video is not None
    return played.video.write(out), result


__all__ = [
    "OFFLINE_COLUMNS",
    "OfflineCost",
    "SetProgress",
    "default_seed",
    "evaluate_offline",
    "export_policy",
    "offline_cost",
    "render_video",
    "run_folder_of",
]
