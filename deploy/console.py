"""What `up` shows: the live table (progress with bar and ETA, evaluations, processes), the
progress line of a run without a terminal and the end-of-run summary, all read from the
`LiveState` the supervisor fills from the run's messages."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Group
from rich.table import Table

from mvd.config import RunConfig, camera_set_name, eval_camera_sets, train_cameras
from mvd.failures import parse_schedule
from mvd.runlog import RATE_MIN_STEPS, WindowRate
from protocol.messages import EvalResult, Progress

EvalSeries = tuple[str, str]
"""(camera set, failure schedule): a joined `evaluate --fail` has a row of its own."""


@dataclass
class LiveState:
    progress: Progress | None = None
    evals: dict[EvalSeries, EvalResult] = field(default_factory=dict)
    """The latest result per camera set and failure schedule."""
    best: dict[EvalSeries, EvalResult] = field(default_factory=dict)
    """The best final-step success per camera set and failure schedule (the earliest on ties)."""
    rate: WindowRate = field(default_factory=lambda: WindowRate(min_count=RATE_MIN_STEPS))
    alive: set[str] = field(default_factory=set)
    heartbeats: dict[str, float] = field(default_factory=dict)
    """process id -> monotonic time of its last heartbeat."""
    lock: threading.Lock = field(default_factory=threading.Lock)


def eval_series(r: EvalResult) -> EvalSeries:
    """Which evaluation series a result belongs to: (camera set, failure schedule)."""
    return (r.camera_set, r.fail_schedule or "")


def label(key: EvalSeries) -> str:
    return key[0] + (f" (failing {key[1]})" if key[1] else "")


def eta(cfg: RunConfig, state: LiveState, p: Progress) -> tuple[float | None, str]:
    """(env steps per second over the window, the time left to the budget as text)."""
    with state.lock:
        rate = state.rate.per_s()
    left = cfg.total_steps - p.env_steps
    if p.done or left <= 0:
        return rate, "done"
    if not rate:
        return rate, "-"
    s = left / rate
    return (
        rate,
        f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min" if s >= 60 else f"{s:.0f} s",
    )


def progress_line(cfg: RunConfig, state: LiveState) -> str:
    """One line for logs (no terminal): steps, rate, ETA, updates, latest success per set."""
    with state.lock:
        p = state.progress
        evals = dict(state.evals)
    if p is None:
        return f"run {cfg.run_id}: waiting for the learner's first progress"
    rate, left = eta(cfg, state, p)
    pct = 100.0 * min(p.env_steps, cfg.total_steps) / cfg.total_steps
    ev = ", ".join(f"{label(k)} {r.success_rate:.2f}" for k, r in sorted(evals.items()))
    return (
        f"run {cfg.run_id}: env steps {p.env_steps:,}/{cfg.total_steps:,} "
        f"({pct:.0f} %), {'-' if rate is None else f'{rate:.1f}'} steps/s, ETA {left}, "
        f"updates {p.updates:,}, policy v{p.policy_version}" + (f"; success {ev}" if ev else "")
    )


def summary(cfg: RunConfig, state: LiveState, folder: Path, *, finished: bool) -> str:
    """The end-of-run (or Ctrl-C) summary: where the results are, what they say, how to go on."""
    with state.lock:
        p = state.progress
        evals = dict(state.evals)
        best = dict(state.best)
    steps = 0 if p is None else p.env_steps
    how = "finished" if finished else "stopped (resume it with the command below)"
    lines = [
        f"run {cfg.run_id} {how}: {steps:,}/{cfg.total_steps:,} env steps, "
        f"{0 if p is None else p.updates:,} updates",
        f"run folder: {folder} (progress.csv, eval.csv, checkpoints/, logs/, tb/)",
    ]
    for k in sorted(evals):
        last, top = evals[k], best[k]
        lines.append(
            f"  {label(k)}: best success {top.success_rate:.2f} at {top.env_step:,} steps, "
            f"last {last.success_rate:.2f} at {last.env_step:,}"
        )
    if not evals:
        lines.append("  no evaluation received")
    resume = f"mvd-cluster up --run {cfg.run_id} --runs-dir {cfg.runs_dir}"
    if finished:
        lines.append(f"train on: {resume} --steps {2 * cfg.total_steps}")
    else:
        lines.append(f"resume: {resume}")
    return "\n".join(lines)


def table(cfg: RunConfig, state: LiveState, processes: list[tuple[str, str, int]]) -> Group:
    """The live table; `processes`: (name, state, restarts) of each child."""
    with state.lock:
        p = state.progress
        evals = dict(state.evals)
    top = Table(title=f"mvd-cluster run {cfg.run_id} ({cfg.env.task})", expand=False)
    for col in (
        "env steps",
        "progress",
        "ETA",
        "env steps/s",
        "updates",
        "updates/s",
        "UTD",
        "policy lag",
        "replay",
        "dropped",
    ):
        top.add_column(col, justify="right")
    if p is not None:
        rate, left = eta(cfg, state, p)
        frac = min(1.0, p.env_steps / cfg.total_steps)
        bar = "#" * round(20 * frac) + "." * (20 - round(20 * frac))
        top.add_row(
            f"{p.env_steps:,}/{cfg.total_steps:,}",
            f"{bar} {100 * frac:.0f} %",
            left,
            "-" if rate is None else f"{rate:.1f}",
            f"{p.updates:,}",
            f"{p.updates_per_s:.2f}",
            f"{p.utd:.2f}",
            f"{p.policy_lag_min}/{p.policy_lag_avg:.1f}/{p.policy_lag_max}",
            f"{p.replay_size:,} ({p.replay_bytes / 2**20:.0f} MiB)",
            str(sum(p.drops.values())),
        )
    ev = Table(title="evaluation (final-step success)")
    for col in ("camera set", "cameras failing", "env step", "policy", "success", "return"):
        ev.add_column(col)
    all_cams = train_cameras(cfg)
    own = parse_schedule(cfg.evaluator.fail_schedule).text or ""
    series = [(camera_set_name(cams, all_cams), own) for cams in eval_camera_sets(cfg)]
    series += sorted(k for k in evals if k not in series)  # joined evaluators
    for key in series:
        r = evals.get(key)
        cells = ("-",) * 4
        if r is not None:
            cells = (
                f"{r.env_step:,}",
                str(r.policy_version),
                f"{r.success_rate:.2f}",
                f"{r.mean_return:.1f}",
            )
        ev.add_row(key[0], key[1] or "-", *cells)
    procs = Table(title="processes")
    for col in ("process", "alive", "restarts"):
        procs.add_column(col)
    for name, what, restarts in processes:
        procs.add_row(name, what, str(restarts))
    return Group(top, ev, procs)


__all__ = [
    "EvalSeries",
    "LiveState",
    "eta",
    "eval_series",
    "label",
    "progress_line",
    "summary",
    "table",
]
