"""The run folder and its machine-readable logs.

The design in full: docs/design/mvd.runlog.md.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger("mvd.runlog")


def finite_value(row: Mapping[str, str], column: str) -> float | None:
    """A CSV cell as a finite float; None if missing, not a number, NaN or infinite."""
    try:
        v = float(row[column])
    except (KeyError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


PROGRESS_COLUMNS = (
    "time",  # unix seconds
    "env_steps",  # env steps ingested by the learner (all actors)
    "updates",  # gradient updates done
    "policy_version",  # weights broadcasts so far
    "acting_policy_version",  # newest policy version that acted in an ingested chunk
    "replay_size",  # transitions in the replay buffer
    "replay_bytes",  # bytes allocated by the replay buffer
    "utd",  # achieved updates per env step since init_steps
    "policy_lag_min",  # learner policy_version - version that acted, over the last interval
    "policy_lag_avg",
    "policy_lag_max",
    "ingest_steps_per_s",  # env steps ingested per second over the last interval
    "updates_per_s",  # updates per second over the last interval
    "learner_wait_s",  # cumulative seconds the learner waited for data (rate limiter)
    "dropped",  # messages dropped: undecodable, foreign, refused by the learner (all reasons)
    "seq_gaps",  # transitions chunks missing (sequence gaps over all actors)
    "critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q",
    "mvd_shared",
    "mvd_private",
    "recon_loss",
    "policy_lag_updates_avg",  # updates from the broadcast of the acting weights to the ingest
    "policy_lag_updates_max",
    "ingest_steps_per_s_window",  # env steps ingested per second over the last 30 s, or the
    # last RATE_MIN_STEPS steps when they took longer (never a spurious 0 between two bursts of
    # chunks; ingest_steps_per_s is the last interval's)
    "episodes",  # training episodes ended (all actors) since this learner process started
    "episode_return",  # mean return of the last 10 training episodes (all actors; CleanRL's
    # charts/episodic_return); per actor: episodes.csv and TensorBoard charts/<actor>/...
    "episode_success",  # final-step success rate of the same episodes
    "replay_unlinked",  # transitions the replay dropped (an episode's chunks out of order)
    "actor_restarts",  # actor sequences that began again (a restarted actor)
    "vib_kl",  # VIB's KL term (NaN for other representations)
)

EPISODE_COLUMNS = (
    "time",  # unix seconds when the learner ingested the episode's last chunk
    "env_steps",  # learner env steps then
    "actor",  # process id of the actor
    "episode_id",
    "steps",  # decisions in the episode
    "return",  # sum of its rewards
    "success",  # 1 if info["is_success"] after its last step, else 0
    "policy_version",  # the version that chose the last chunk's first action
)

EVAL_COLUMNS = (
    "time",  # unix seconds
    "env_step",  # learner env steps when the evaluation started
    "policy_version",  # weights version evaluated
    "camera_set",  # 'all' or cameras joined by '+'
    "episodes",
    "mean_return",
    "std_return",
    "success_rate",  # final-step success (the paper's metric)
    "any_success_rate",  # success at any step of the episode
    "fail_schedule",  # camera failure schedule ('' = none)
    "wall_s",  # seconds the evaluation took
    "evaluator",  # process id of the evaluator
)


LEARNER_LOCK = "learner.lock"


def run_dir(runs_dir: str | Path, run_id: str) -> Path:
    path = Path(runs_dir) / run_id
    for sub in ("checkpoints", "figures"):
        (path / sub).mkdir(parents=True, exist_ok=True)
    return path


class CsvLog:
    """Append-only CSV with a fixed header; safe for several processes appending at once.

    A write that fails (disk full, I/O error) never raises and never leaves half a row: the
    file is cut back to where the row began, the row is held (at most `max_pending`; older
    ones beyond that are counted in `lost`) and written before the next row, so once the disk
    has room again nothing is missing. `write_errors` counts the failures (the learner and
    evaluators put it in their heartbeats; the supervisor's console says so)."""

    def __init__(self, path: str | Path, columns: Sequence[str], *, max_pending: int = 100_000):
        self.path = Path(path)
        self.columns = tuple(columns)
        self._header: tuple[str, ...] | None = None
        """The file's own header, when it was begun with other columns (older code)."""
        self.pending: deque[Mapping[str, Any]] = deque()
        self.max_pending = max_pending
        self.write_errors = 0
        self.lost = 0
        self.last_error = ""

    def append(self, row: Mapping[str, Any]) -> bool:
        """Write `row` (after any rows held by earlier failures); False if it is held."""
        unknown = set(row) - set(self.columns)
        if unknown:
            raise ValueError(f"{self.path.name}: unknown columns {sorted(unknown)}")
        self.pending.append(row)
        if len(self.pending) > self.max_pending:
            self.pending.popleft()
            self.lost += 1
        try:
            self._write(self.pending)
        except OSError as e:
            self.write_errors += 1
            self.last_error = f"{self.path}: {e.strerror or e}"
            if self.write_errors == 1 or self.write_errors % 100 == 0:
                log.warning(
                    "cannot write %s (%d rows held, retried with the next row)",
                    self.last_error,
                    len(self.pending),
                )
            return False
        self.pending.clear()
        return True

    def _write(self, rows: Iterable[Mapping[str, Any]]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            size = os.fstat(fd).st_size
            buf = io.StringIO()
            if size == 0:
                buf.write(",".join(self.columns) + "\n")
                self._header = self.columns
            elif self._header is None:
                first = os.pread(fd, 1 << 16, 0).split(b"\n", 1)[0].decode()
                self._header = tuple(next(csv.reader([first]), ())) or self.columns
            writer = csv.DictWriter(
                buf, fieldnames=self._header, lineterminator="\n", extrasaction="ignore"
            )
            for row in rows:
                writer.writerow({k: _fmt(v) for k, v in row.items()})
            data = buf.getvalue().encode()
            try:
                written = 0
                while written < len(data):  # os.write may write part of it
                    written += os.write(fd, data[written:])
            except OSError:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, size)  # no half row: the file ends where it did
                raise
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def read(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) >= 1e5 else f"{v:.6g}"
    if isinstance(v, tuple | list):
        return "+".join(map(str, v))
    return v


RATE_WINDOW_S = 30.0
RATE_MIN_STEPS = 100
"""The env-step rates people read (`up`'s line and table, progress.csv's window column) span
at least this many steps: ten chunks of 10."""


class WindowRate:
    """Steps per second over the last `window_s` seconds of (time, count) points: chunks come in
    bursts, so never a spurious 0 between two; a count that goes back (a learner resumed from an
    older checkpoint) starts the window again. None until two points span `min_span_s`. The
    learner's `ingest_steps_per_s_window` column and the supervisor's steps/s.

    `min_count`: the window also reaches back until it spans that many counts (at most
    `max_window_s`): a slow run (an MVD run at 0.3 env steps/s sends a 10-step chunk every
    30 s) reads a steady rate instead of 0.0, 0.3 and 0.6 in turn."""

    def __init__(
        self,
        window_s: float = RATE_WINDOW_S,
        min_span_s: float = 1.0,
        *,
        min_count: int = 0,
        max_window_s: float = 1800.0,
    ) -> None:
        self.window_s, self.min_span_s = window_s, min_span_s
        self.min_count, self.max_window_s = min_count, max_window_s
        self.points: deque[tuple[float, int]] = deque()

    def add(self, t: float, count: int) -> float | None:
        """Add a point (monotonic seconds, a count that only grows); the rate now."""
        if self.points and count < self.points[-1][1]:
            self.points.clear()
        self.points.append((t, count))
        while len(self.points) > 2:
            t1, c1 = self.points[1]  # the window's start if the oldest point goes
            spans = t - t1 >= self.window_s and count - c1 >= self.min_count
            if not (spans or t - self.points[0][0] > self.max_window_s):
                break
            self.points.popleft()
        return self.per_s()

    def per_s(self) -> float | None:
        if len(self.points) < 2:
            return None
        (t0, s0), (t1, s1) = self.points[0], self.points[-1]
        return (s1 - s0) / (t1 - t0) if t1 - t0 >= self.min_span_s else None


def write_json(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write JSON atomically (temporary file, fsync, rename): a reader sees the old file or the
    new one, never half of one. The temporary file is this process's own (two processes may
    write the same file, e.g. a run's config.json) and is removed if the write fails."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class Scalars:
    """TensorBoard scalars, opened lazily (tensorboard's import costs ~1 s).

    A write error (disk full) never raises: the writer is dropped, `write_errors` counted, one
    warning logged, and the first `add` after `retry_s` opens a new event file (TensorBoard
    reads every file of the folder); the scalars meanwhile are in progress.csv, which holds its
    rows until it can."""

    def __init__(self, logdir: str | Path, mirror: Any = None, *, retry_s: float = 10.0) -> None:
        self.logdir = str(logdir)
        self._writer: Any = None
        self.write_errors = 0
        self.retry_s = retry_s
        self._retry_at = 0.0
        self.mirror = mirror
        """Another logger given every scalar (`WandbScalars`), or None."""

    def add(self, values: Mapping[str, float], step: int, prefix: str = "") -> None:
        if self.mirror is not None:
            self.mirror.add(values, step, prefix)
        try:
            if self._writer is None:
                if time.monotonic() < self._retry_at:
                    return
                from torch.utils.tensorboard import SummaryWriter

                _quiet_writer_threads()
                self._writer = SummaryWriter(self.logdir)
            for k, v in values.items():
                self._writer.add_scalar(prefix + k, v, step)
        except OSError as e:
            self._failed(e)

    def flush(self) -> None:
        if self._writer is not None:
            try:
                self._writer.flush()
            except OSError as e:
                self._failed(e)

    def _failed(self, e: OSError) -> None:
        """A write error: counted, said, and the writer dropped (reopened after `retry_s`)."""
        self.write_errors += 1
        self._retry_at = time.monotonic() + self.retry_s
        log.warning(
            "cannot write TensorBoard scalars to %s: %s (trying again in %.0f s)",
            self.logdir,
            e,
            self.retry_s,
        )
        self._drop_writer()

    def _drop_writer(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()

    def close(self) -> None:
        if self.mirror is not None:
            self.mirror.close()
        self.flush()
        self._drop_writer()


def _quiet_writer_threads() -> None:
    """TensorBoard writes from a thread of its own, which dies on a write error printing a
    traceback; the writer raises the same error at its next call, where `Scalars` counts it.
    Silence the thread's report (only OSError, only tensorboard's threads)."""
    previous = threading.excepthook
    if getattr(previous, "mvd_quiet", False):
        return

    def hook(args: Any) -> None:
        thread_module = type(args.thread).__module__ if args.thread is not None else ""
        if isinstance(args.exc_value, OSError) and thread_module.startswith("tensorboard."):
            return
        previous(args)

    hook.mvd_quiet = True  # type: ignore[attr-defined]
    threading.excepthook = hook


class WandbScalars:
    """The TensorBoard scalars, the same names, in a Weights & Biases run (`logging.wandb`).

    Every value is logged against the custom x-axis `env_step` (`define_metric`), not wandb's
    own step: evaluations arrive after the progress rows of later steps, and wandb drops a row
    whose own step goes back. The W&B run's id is the run id with `resume="allow"`, so a
    resumed run continues its W&B run. An error of wandb (no network, no login) is logged once
    and turns the mirror off: training never stops for it."""

    def __init__(
        self, run_id: str, folder: str | Path, *, project: str, mode: str, config: Mapping[str, Any]
    ) -> None:
        import wandb  # the `tracking` extra

        self._wandb = wandb
        self.run: Any = wandb.init(
            project=project,
            name=run_id,
            id=run_id,
            resume="allow",
            dir=str(folder),
            config=dict(config),
            mode=os.environ.get("WANDB_MODE") or mode,  # type: ignore[arg-type]
        )
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")
        self.failed = False

    def add(self, values: Mapping[str, float], step: int, prefix: str = "") -> None:
        if self.failed:
            return
        try:
            self.run.log({"env_step": step, **{prefix + k: float(v) for k, v in values.items()}})
        except Exception as e:  # wandb's own errors are many kinds: none may stop training
            self.failed = True
            log.warning("Weights & Biases logging stopped: %s", e)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.run.finish()
