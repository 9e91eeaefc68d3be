"""`mvd-cluster sweep`: the paper's grid of runs (tasks x methods x seeds), then its figure.

The design in full: docs/design/experiments.sweep.md.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from deploy import options as o
from deploy.runs import progress_steps
from experiments.launch import METHODS, cameras_of, method_options, run_id, spawn_run, up_args
from experiments.records import RunRecord, now_iso
from mvd.config import PRESETS, ConfigError, RunConfig
from mvd.runlog import PROGRESS_COLUMNS, CsvLog, write_json
from mvd.suggest import did_you_mean

DONE = "DONE"
POLL_S = 0.5


@dataclass(frozen=True)
class SweepRun:
    task: str
    method: str
    seed: int
    cfg: RunConfig
    """The run's resolved config (validated before anything starts)."""
    args: tuple[str, ...]
    """CLI arguments after the subcommand, without per-slot ones."""

    @property
    def run_id(self) -> str:
        return self.cfg.run_id

    @property
    def path(self) -> Path:
        return Path(self.cfg.runs_dir) / self.cfg.run_id


def allowed_methods() -> str:
    return ", ".join([*METHODS, "single:<camera>", "single:each"])


def expand_methods(methods: Sequence[str], tasks: Sequence[str]) -> dict[str, list[str]]:
    """task -> its method strings, 'single:each' expanded; ConfigError for unknown names."""
    out: dict[str, list[str]] = {t: [] for t in tasks}
    for m in methods:
        if m in METHODS:
            for t in tasks:
                out[t].append(m)
            continue
        kind, _, cam = m.partition(":")
        if kind != "single" or not cam:
            raise ConfigError(f"--methods={m!r} is invalid: allowed one of {allowed_methods()}")
        known = {t: cameras_of(t) for t in tasks}
        if cam != "each" and not any(cam in cams for cams in known.values()):
            every = sorted({c for cams in known.values() for c in cams})
            raise ConfigError(
                f"--methods={m!r} is invalid: allowed single:<camera> with a camera of the tasks "
                f"({', '.join(every)}) or single:each"
            )
        for t, cams in known.items():
            # A camera of another task is not a run of this one (e.g. third_person_front on
            # MetaWorld): skipped, not an error.
            out[t].extend(f"single:{c}" for c in cams if cam in ("each", c))
    return {t: list(dict.fromkeys(ms)) for t, ms in out.items()}


def skipped_combinations(methods: Sequence[str], tasks: Sequence[str]) -> list[str]:
    """'single:<camera>' x task pairs left out because the task has no such camera (tasks are
    known task names: call after `grid`)."""
    out = []
    for m in methods:
        kind, _, cam = m.partition(":")
        if kind == "single" and cam not in ("", "each"):
            out += [f"{m} on {t}" for t in tasks if cam not in cameras_of(t)]
    return out


def grid(
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: int,
    *,
    steps: int | None = None,
    sets: Sequence[str] = (),
    runs_dir: str = "runs",
) -> list[SweepRun]:
    """The runs of the grid, each with its resolved config; ConfigError names the bad option."""
    for t in tasks:
        if t not in PRESETS:
            raise ConfigError(
                f"--tasks={t!r} is invalid{did_you_mean([t], PRESETS)}: allowed "
                f"one of {', '.join(PRESETS)}"
            )
    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"--seeds={seeds!r} is invalid: allowed an integer >= 1")
    runs: list[SweepRun] = []
    for task, task_methods in expand_methods(methods, tasks).items():
        for method in task_methods:
            named, method_sets = method_options(method)
            for seed in range(seeds):
                rid = run_id(task, method, seed)
                named_all = {**named, "run": rid, "seed": seed, "runs_dir": runs_dir}
                if steps is not None:
                    named_all["steps"] = steps
                all_sets = [*sets, *method_sets]
                cfg = o.build_config(task, None, all_sets, **named_all)
                args = up_args(task, named_all, all_sets)
                runs.append(SweepRun(task, method, seed, cfg, tuple(args)))
    return runs


def command(run: SweepRun, *, serial: bool, slot: int = 0, parallel: int = 1) -> list[str]:
    """The subprocess command of a run. `up` gets --no-live and takes a free port on its own
    (unless --set network.listen= says otherwise), so parallel runs never share one; `serial`
    gets --new (the sweep starts a serial run only when it is unfinished, its partial folder set
    aside already: `set_aside_partial`)."""
    del slot, parallel  # kept for callers: ports are no longer per slot
    cmd = [sys.executable, "-m", "deploy.cli", "serial" if serial else "up", *run.args]
    cmd.append("--new" if serial else "--no-live")
    return cmd


def finished(path: Path, total_steps: int) -> str | None:
    """Why the run in `path` is finished for a budget of `total_steps`, or None."""
    marker = path / DONE
    if marker.is_file():
        try:
            done_steps = int(json.loads(marker.read_text()).get("total_steps", 0))
        except (ValueError, AttributeError):
            done_steps = 0
        if done_steps >= total_steps:
            return f"{DONE} marker ({done_steps} steps)"
    rows = CsvLog(path / "progress.csv", PROGRESS_COLUMNS).read()
    if rows:
        try:
            last = int(float(rows[-1]["env_steps"]))
        except (KeyError, TypeError, ValueError):
            return None
        if last >= total_steps:
            return f"progress.csv at {last} env steps"
    return None


def set_aside_partial(path: Path, runs_dir: Path) -> Path | None:
    """Move an unfinished run folder to <runs-dir>/partial/<run_id>-<unix time> (None if there
    is nothing to move). `serial` cannot resume: it would start over and append a second
    series to the same eval.csv. partial/ is one level deeper than run folders, so
    ``plot <runs-dir>`` does not pick these up."""
    if not ((path / "progress.csv").exists() or (path / "eval.csv").exists()):
        return None
    dest = runs_dir / "partial" / f"{path.name}-{int(time.time())}"
    dest.parent.mkdir(parents=True, exist_ok=True)
    path.rename(dest)
    return dest


@dataclass
class _Active:
    run: SweepRun
    record: RunRecord
    proc: subprocess.Popen[bytes]
    t0: float
    slot: int


def run_sweep(
    runs: Sequence[SweepRun],
    *,
    runs_dir: str | Path,
    serial: bool = False,
    parallel: int = 1,
    console: Console | None = None,
    meta: dict[str, Any] | None = None,
) -> list[RunRecord]:
    """Run (or skip) every run, N at a time; write sweep.json as it goes; draw the figure."""
    console = console or Console(highlight=False, soft_wrap=True)
    root = Path(runs_dir)
    (root / "logs").mkdir(parents=True, exist_ok=True)
    records = [
        RunRecord(r.run_id, r.method, r.seed, task=r.task, target=r.cfg.total_steps) for r in runs
    ]
    started = time.time()
    summary = root / "sweep.json"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(started))
    record = root / "sweeps" / f"sweep-{stamp}.json"
    n = 1
    while record.exists():  # two sweeps started in one second
        n += 1
        record = root / "sweeps" / f"sweep-{stamp}-{n}.json"
    record.parent.mkdir(parents=True, exist_ok=True)

    def save(figure: str = "") -> None:
        data = {
            **(meta or {}),
            "started": started,
            "wall_s": round(time.time() - started, 3),
            "figure": figure,
            "record": str(record),
            "runs": [dataclasses.asdict(r) for r in records],
        }
        write_json(record, data)
        write_json(summary, data)

    pending: deque[tuple[SweepRun, RunRecord]] = deque()
    for run, rec in zip(runs, records, strict=True):
        why = finished(run.path, run.cfg.total_steps)
        if why:
            rec.status, rec.note = "skipped", f"finished: {why}"
            console.print(f"skip {run.run_id}: finished ({why})")
        else:
            pending.append((run, rec))
    save()
    if pending:
        from deploy.cost import total_line

        todo = [(run.cfg, progress_steps(run.path)) for run, _ in pending]
        console.print(total_line("sweep", todo, say=console.print))
    active: list[_Active] = []
    bar = Progress(
        TextColumn("[bold]sweep[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
    )
    try:
        with bar:
            task = bar.add_task("", total=len(runs), completed=len(runs) - len(pending))
            while pending or active:
                free = [s for s in range(parallel) if s not in {a.slot for a in active}]
                while pending and free:
                    run, rec = pending.popleft()
                    active.append(_launch(run, rec, root, serial, free.pop(0), parallel, console))
                save()
                bar.update(task, description=", ".join(a.run.run_id for a in active))
                time.sleep(POLL_S)
                for a in [a for a in active if a.proc.poll() is not None]:
                    active.remove(a)
                    _finish(a, console)
                    bar.advance(task)
                    save()
    except KeyboardInterrupt:
        for a in active:
            a.proc.send_signal(signal.SIGINT)  # clusters shut down their roles on SIGINT
        for a in active:
            try:
                a.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                a.proc.terminate()
                a.proc.wait()
            _end_slice(a, "interrupted")
        save()
        raise
    figure = _figure(runs, root / "figures" / "sweep.png", console)
    save(figure)
    console.print(f"summary: {record} (latest also in {summary})")
    return records


def _launch(
    run: SweepRun,
    rec: RunRecord,
    root: Path,
    serial: bool,
    slot: int,
    parallel: int,
    console: Console,
) -> _Active:
    cmd = command(run, serial=serial, slot=slot, parallel=parallel)
    if serial:
        aside = set_aside_partial(run.path, root)
        if aside is not None:
            console.print(f"note: serial runs do not resume: moved {run.path} to {aside}")
    log = root / "logs" / f"{run.run_id}.log"
    rec.status = "running"
    rec.slices.append({"start": now_iso(), "command": cmd, "log": str(log)})
    console.print(f"start {run.run_id}: mvd-cluster {' '.join(cmd[3:])}")
    with log.open("ab") as f:
        proc = spawn_run(cmd, f, own_session=False)
    return _Active(run, rec, proc, time.monotonic(), slot)


def _end_slice(a: _Active, outcome: str) -> float:
    """Close the run's slice with its exit and outcome (its status too); the wall seconds."""
    wall_s = round(time.monotonic() - a.t0, 3)
    rec = a.record
    rec.status = outcome
    rec.steps = progress_steps(a.run.path)
    rec.slices[-1].update(end=now_iso(), exit=a.proc.returncode, outcome=outcome)
    return wall_s


def _finish(a: _Active, console: Console) -> None:
    rec = a.record
    if a.proc.returncode == 0:
        wall_s = _end_slice(a, "done")
        write_json(
            a.run.path / DONE,
            {"total_steps": a.run.cfg.total_steps, "finished": time.time(), "wall_s": wall_s},
        )
        console.print(f"done {rec.run_id} in {wall_s:.0f} s")
    else:
        _end_slice(a, "failed")
        log = rec.slices[-1]["log"]
        console.print(f"[red]FAILED[/] {rec.run_id} (exit {rec.exit}); log: {log}")


def _figure(runs: Sequence[SweepRun], out: Path, console: Console) -> str:
    from mvd.analysis.plot import plot_runs

    dirs = [r.path for r in runs if (r.path / "config.json").is_file()]
    try:
        _, paths = plot_runs(dirs, out)
    except ValueError as e:
        console.print(f"no figure: {e}")
        return ""
    console.print(f"figure: {paths[0]}")
    return str(paths[0])


__all__ = [
    "DONE",
    "SweepRun",
    "allowed_methods",
    "command",
    "expand_methods",
    "finished",
    "grid",
    "run_id",
    "run_sweep",
    "set_aside_partial",
    "skipped_combinations",
]
