"""The paper's result figures from run folders: gather the numbers, then draw them.

The design in full: docs/design/mvd.analysis.plot.md.
"""

from __future__ import annotations

import math
import re
import warnings
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter
from numpy.typing import NDArray

from mvd.config import PRESETS, MVDConfig, RunConfig, load_config_file, train_cameras
from mvd.envs.specs import TASKS, task_spec
from mvd.failures import RandomFailures, parse_schedule
from mvd.runlog import EVAL_COLUMNS, CsvLog, finite_value

Metric = Literal["success", "return"]
METRICS: dict[str, tuple[str, str]] = {
    "success": ("success_rate", "success rate"),
    "return": ("mean_return", "mean return"),
}
"""metric -> (eval.csv column, axis label)."""
ALL = "all"
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")
"""One per legend entry (method), in legend order (cycled past ten)."""
MARKERS_PER_LINE = 8
_METHOD_ORDER = ("mvd", "mvd_shared_only", "randomised", "vib", "single")
_MVD_NAMES = {"shared_negatives": "-shared neg", "private_negatives": "-private neg"}


@dataclass(frozen=True)
class Curve:
    """One line: a method on a camera set of a task, over seeds."""

    steps: NDArray[np.int64]
    mean: NDArray[np.float64]
    std: NDArray[np.float64]
    """Standard deviation over seeds (ddof 0; 0 where one seed)."""
    n_seeds: NDArray[np.int64]
    """Seeds that have a value at each step."""
    seeds: tuple[int, ...]


@dataclass(frozen=True)
class FigureData:
    """Every curve of a figure, keyed by (task, column, method label)."""

    metric: Metric
    curves: dict[tuple[str, str, str], Curve]
    x_label: str = "environment steps"
    by_failure: bool = False
    notes: tuple[str, ...] = field(default=())
    """Warnings met while gathering (skipped folders, duplicate seeds)."""

    def tasks(self) -> list[str]:
        names = {t for t, _, _ in self.curves}
        order = list(TASKS)
        return sorted(names, key=lambda t: (order.index(t) if t in order else len(order), t))

    def columns(self, task: str) -> list[str]:
        """'all', then single cameras in the task's order, then other sets."""
        cams = task_spec(task).cameras
        cols = {c for t, c, _ in self.curves if t == task}

        def key(col: str) -> tuple[int, int, list[int], str]:
            if col == ALL:
                return (0, 0, [], col)
            parts = col.split("+")
            idx = [cams.index(p) if p in cams else len(cams) for p in parts]
            return (1 if len(parts) == 1 else 2, len(parts), idx, col)

        return sorted(cols, key=key)

    def methods(self, task: str | None = None, column: str | None = None) -> list[str]:
        labels = {
            m
            for t, c, m in self.curves
            if (task is None or t == task) and (column is None or c == column)
        }
        return sorted(labels, key=_method_key)


# -- reading run folders -------------------------------------------------------------------------


@dataclass(frozen=True)
class RunInfo:
    path: Path
    cfg: RunConfig
    label: str

    @property
    def task(self) -> str:
        return self.cfg.env.task


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run folders (holding config.json) among `paths`; a folder of run folders is expanded."""
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.json").is_file():
            found = [p]
        else:
            found = sorted(q.parent for q in p.glob("*/config.json"))
        out.extend(q for q in found if q not in out)
    return out


def load_run(path: str | Path) -> RunInfo:
    cfg = RunConfig.from_dict(load_config_file(Path(path) / "config.json"))
    return RunInfo(Path(path), cfg, method_label(cfg))


def _default_bases() -> dict[str, str]:
    out: dict[str, str] = {}
    for p in PRESETS.values():
        task = p.get("env", {}).get("task")
        if task:
            out.setdefault(task, p.get("agent", {}).get("base", "sac_ae"))
    return out


def method_label(cfg: RunConfig) -> str:
    """The legend label of a run: agent.method, with what distinguishes an ablation.

    "single:<camera>" for single-camera runs; MVD settings that differ from the defaults
    ("mvd (reference)", "mvd bilinear", "mvd -shared neg", "mvd temperature=0.2"); the base
    algorithm where it is not the task preset's ("mvd (drq)"); the training cameras where they
    are a subset of the task's ("mvd [first_person+third_person_side]").
    """
    method = cfg.agent.method
    cams = train_cameras(cfg)
    if method == "single":
        label = f"single:{cams[0]}"
    else:
        label = method
        if method in ("mvd", "mvd_shared_only"):
            default = MVDConfig()
            for f in fields(MVDConfig):
                value, ref = getattr(cfg.agent.mvd, f.name), getattr(default, f.name)
                if value == ref:
                    continue
                if f.name == "variant":
                    label += f" ({value})"
                elif f.name == "similarity":
                    label += f" {value}"
                elif f.name in _MVD_NAMES:
                    label += " " + _MVD_NAMES[f.name]
                else:
                    label += f" {f.name}={value}"
        if set(cams) != set(task_spec(cfg.env.task).cameras):
            label += f" [{'+'.join(cams)}]"
    if cfg.agent.base != _default_bases().get(cfg.env.task, "sac_ae"):
        label += f" ({cfg.agent.base})"
    return label


def column_name(camera_set: str, run_cameras: Sequence[str], task: str) -> str:
    """The figure column of an eval.csv camera_set: 'all' when it is every camera of the task."""
    cams = task_spec(task).cameras
    names = list(run_cameras) if camera_set == ALL else camera_set.split("+")
    if set(names) == set(cams) and len(cams) > 1:
        return ALL
    return "+".join(sorted(names, key=lambda c: cams.index(c) if c in cams else len(cams)))


def _rows(run: RunInfo) -> list[dict[str, str]]:
    return CsvLog(run.path / "eval.csv", EVAL_COLUMNS).read()


# -- aggregation --------------------------------------------------------------------------------


def aggregate(per_seed: Mapping[int, Sequence[tuple[int, float]]], bin_width: int = 1) -> Curve:
    """Mean ± std over seeds of (env_step, value) points, binned to `bin_width` (module doc)."""
    if bin_width < 1:
        raise ValueError(f"bin_width must be >= 1, got {bin_width}")
    binned: dict[int, dict[int, float]] = {}
    for seed, points in per_seed.items():
        acc: dict[int, list[float]] = defaultdict(list)
        for step, value in points:
            acc[(int(step) // bin_width) * bin_width].append(float(value))
        binned[seed] = {b: float(np.mean(v)) for b, v in acc.items()}
    steps = sorted({b for d in binned.values() for b in d})
    mean, std, n = [], [], []
    for b in steps:
        vals = np.array([d[b] for d in binned.values() if b in d])
        mean.append(vals.mean())
        std.append(vals.std())
        n.append(len(vals))
    return Curve(
        np.array(steps, dtype=np.int64),
        np.array(mean, dtype=np.float64),
        np.array(std, dtype=np.float64),
        np.array(n, dtype=np.int64),
        tuple(sorted(per_seed)),
    )


Points = dict[tuple[str, str, str], dict[int, list[tuple[int, float]]]]


class _Notes:
    """Warnings, each said once: `add` of a message already met records where it was met
    again (a run folder) and counts it; `lines` folds those into one line per message."""

    MAX_NAMED = 4

    def __init__(self) -> None:
        self._met: dict[tuple[str, str], list[str]] = {}  # (message, unit) -> where, per time

    def add(self, message: str, where: str | Path = "", *, unit: str = "") -> None:
        """`message` met at `where` (a run folder); `unit` ("row") names what each time is."""
        self._met.setdefault((message, unit), []).append(str(where))

    def lines(self) -> tuple[str, ...]:
        out = []
        for (message, unit), wheres in self._met.items():
            names = list(dict.fromkeys(w for w in wheres if w))
            more = len(names) - self.MAX_NAMED
            named = ", ".join(names[: self.MAX_NAMED]) + (f" and {more} more" if more > 0 else "")
            count = f" ({len(wheres)} {unit}s)" if unit and len(wheres) > 1 else ""
            out.append(f"{named}: {message}{count}" if named else f"{message}{count}")
        return tuple(out)


def _load_all(run_dirs: Iterable[str | Path], notes: _Notes) -> list[RunInfo]:
    runs = []
    for path in find_runs(run_dirs):
        try:
            runs.append(load_run(path))
        except (OSError, ValueError) as e:  # ConfigError is a ValueError
            notes.add(f"skipped (config.json unreadable: {e})", path)
    return runs


def _duplicate_seeds(runs: Sequence[RunInfo]) -> list[str]:
    """One note per (task, label, seed) held by several run folders (merged as one seed)."""
    groups: dict[tuple[str, str, int], list[str]] = defaultdict(list)
    for r in runs:
        groups[(r.task, r.label, r.cfg.seed)].append(r.path.name)
    return [
        f"{len(names)} run folders are {label} seed {seed} on {task} ({', '.join(names)}): "
        "their evaluations are merged as one seed"
        for (task, label, seed), names in groups.items()
        if len(names) > 1
    ]


def collect(run_dirs: Iterable[str | Path], metric: Metric = "success") -> FigureData:
    """The curves of the paper's figure from run folders (rows with a fail_schedule excluded)."""
    column, _ = METRICS[metric]
    notes = _Notes()
    points: Points = defaultdict(lambda: defaultdict(list))
    widths: dict[tuple[str, str, str], int] = {}
    runs = _load_all(run_dirs, notes)
    for note in _duplicate_seeds(runs):
        notes.add(note)
    for run in runs:
        rows = _rows(run)
        if not rows:
            notes.add("no evaluations yet (eval.csv empty or missing)", run.path)
        cams = train_cameras(run.cfg)
        for row in rows:
            value = finite_value(row, column)
            step = finite_value(row, "env_step")
            if row.get("fail_schedule") or value is None or step is None:
                continue
            key = (run.task, column_name(row["camera_set"], cams, run.task), run.label)
            points[key][run.cfg.seed].append((int(step), value))
            widths[key] = max(widths.get(key, 1), run.cfg.evaluator.eval_every)
    curves = {k: aggregate(v, widths[k]) for k, v in points.items()}
    return FigureData(metric, curves, notes=notes.lines())


class Failure(NamedTuple):
    """What a fixed fail_schedule does, for the failure view."""

    cameras: tuple[str, ...]
    """Every camera that fails."""
    step: int
    """The first failure (agent decisions from 0)."""
    outage: int | None
    """Decisions the first failure lasts; None = to the end of the episode."""


def parse_fail_schedule(schedule: str) -> Failure:
    """'first_person@25' -> Failure(('first_person',), 25, None); 'a@10-20,b+c@30' ->
    Failure(('a', 'b', 'c'), 10, 10) (grammar: mvd/failures.py). ValueError for a random
    schedule ('random:...': no failure step) or an unreadable one."""
    parsed = parse_schedule(schedule)
    if isinstance(parsed, RandomFailures):
        raise ValueError(f"fail_schedule {schedule!r} is random: it has no failure step")
    if not parsed.outages:
        raise ValueError(f"fail_schedule {schedule!r} names no failure")
    events = sorted(parsed.outages, key=lambda o: o.start)
    cams = tuple(dict.fromkeys(c for o in events for c in o.cameras))
    first = events[0]
    return Failure(cams, first.start, None if first.end is None else first.end - first.start)


def collect_failures(run_dirs: Iterable[str | Path], metric: Metric = "success") -> FigureData:
    """Success (or return) against the camera-failure step of rows that have a fail_schedule.

    Column = the failing camera(s) and, for an outage with an end, its length ("first_person
    fails", "first_person fails for 15"), prefixed by the evaluated camera set unless it is
    'all' ("third_person_front | first_person fails"); x = the first failure step (decisions);
    random schedules are skipped with a note.
    per run and schedule the evaluation at the run's latest env step (the final policy) is
    used; mean ± std over seeds at each failure step.
    """
    column, _ = METRICS[metric]
    notes = _Notes()
    latest: dict[tuple[str, str, str, int, int], tuple[int, list[float]]] = {}
    for run in _load_all(run_dirs, notes):
        cams = train_cameras(run.cfg)
        for row in _rows(run):
            value = finite_value(row, column)
            step = finite_value(row, "env_step")
            if not row.get("fail_schedule") or value is None or step is None:
                continue
            try:
                failure = parse_fail_schedule(row["fail_schedule"])
            except ValueError as e:
                notes.add(f"{e}; rows skipped", run.path, unit="row")
                continue
            col = "+".join(failure.cameras) + " fails"
            if failure.outage is not None:
                col += f" for {failure.outage}"
            evaluated = column_name(row["camera_set"], cams, run.task)
            if evaluated != ALL:
                col = f"{evaluated} | {col}"
            key = (run.task, col, run.label, run.cfg.seed, failure.step)
            prev = latest.get(key)
            if prev is None or int(step) > prev[0]:
                latest[key] = (int(step), [value])
            elif int(step) == prev[0]:
                prev[1].append(value)
    points: Points = defaultdict(lambda: defaultdict(list))
    for (task, col, label, seed, fail_step), (_, values) in latest.items():
        points[(task, col, label)][seed].append((fail_step, float(np.mean(values))))
    curves = {k: aggregate(v) for k, v in points.items()}
    return FigureData(
        metric, curves, x_label="camera failure step", by_failure=True, notes=notes.lines()
    )


# -- drawing -------------------------------------------------------------------------------------


def _method_key(label: str) -> tuple[int, str]:
    base = re.split(r"[ :]", label, maxsplit=1)[0]
    order = _METHOD_ORDER.index(base) if base in _METHOD_ORDER else len(_METHOD_ORDER)
    return order, label


def _colour_key(label: str) -> str:
    """Single-camera baselines share one colour and one legend entry (never in one column)."""
    return "single camera" if label.startswith("single:") else label


def pretty_camera_set(column: str) -> str:
    """'all' -> 'all cameras'; 'first_person+third_person_front' -> 'first-person +
    third-person (front)'; camera names inside failure columns are rewritten the same way."""
    if column == ALL:
        return "all cameras"

    def one(m: re.Match[str]) -> str:
        return f"{m.group(1)}-person" + (f" ({m.group(2)})" if m.group(2) else "")

    text = re.sub(r"\b(first|third)_person(?:_([a-z]+))?\b", one, column)
    return text.replace("+", " + ")


def steps_formatter(x: float, _pos: int) -> str:
    """Axis ticks of env steps: 2.5k, 1M."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    if abs(x) >= 1e3:
        return f"{x / 1e3:g}k"
    return f"{x:g}"


def _mark_every(n_points: int, method_index: int) -> tuple[int, int]:
    """matplotlib `markevery` (start, step): about `MARKERS_PER_LINE` markers on a line of
    `n_points`; each method starts at another point, so the markers of overlapping lines fall
    side by side instead of on top of each other (every point when there are few)."""
    step = max(1, n_points // MARKERS_PER_LINE)
    return method_index % step, step


def draw(data: FigureData, *, title: str | None = None) -> Figure:
    """The figure of `data` (a `matplotlib.figure.Figure`): one axis per (task, column).

    ``ax.lines`` of each axis hold one line per method (label = method label, y = mean, in
    `FigureData.methods(task, column)` order; its marker is the method's in every axis); the
    dashed separators are `Line2D`s in ``fig.artists``.
    """
    tasks = data.tasks()
    if not tasks:
        raise ValueError("nothing to draw: no evaluations in the given runs")
    columns = {t: data.columns(t) for t in tasks}
    ncols = max(len(c) for c in columns.values())
    separator = not data.by_failure and any(c[0] == ALL and len(c) > 1 for c in columns.values())
    # A narrow empty grid column after the first holds the dashed line.
    ratios = [1.0, 0.18, *([1.0] * (ncols - 1))] if separator else [1.0] * ncols
    legend_keys = list(dict.fromkeys(_colour_key(m) for m in data.methods()))
    cmap = [f"C{k}" for k in range(10)]
    colours = {k: cmap[i % len(cmap)] for i, k in enumerate(legend_keys)}
    markers = {k: MARKERS[i % len(MARKERS)] for i, k in enumerate(legend_keys)}
    order = {k: i for i, k in enumerate(legend_keys)}
    width, row_h, title_h = 3.0 * ncols + 0.9, 2.4, 0.6
    legend_h = 0.25 * math.ceil(len(legend_keys) / 4) + 0.2
    height = row_h * len(tasks) + legend_h + title_h
    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(
        len(tasks),
        len(ratios),
        width_ratios=ratios,
        left=0.9 / width,
        right=1 - 0.15 / width,
        bottom=(legend_h + 0.45) / height,
        top=1 - title_h / height,
        wspace=0.08,
        hspace=0.45,
    )
    _, metric_label = METRICS[data.metric]
    handles: dict[str, Line2D] = {}
    for r, task in enumerate(tasks):
        row_axes: list[Axes] = []
        for k, col in enumerate(columns[task]):
            g = k + 1 if separator and k > 0 else k
            share = row_axes[0] if row_axes else None
            ax = fig.add_subplot(gs[r, g], sharex=share, sharey=share)  # one step axis a row
            row_axes.append(ax)
            for label in data.methods(task, col):
                curve = data.curves[(task, col, label)]
                key = _colour_key(label)
                (line,) = ax.plot(
                    curve.steps,
                    curve.mean,
                    label=label,
                    color=colours[key],
                    lw=1.6,
                    marker=markers[key],
                    ms=5,
                    mfc="none",
                    mew=1.2,  # open: two on one point show
                    markevery=_mark_every(len(curve.steps), order[key]),
                )
                ax.fill_between(
                    curve.steps,
                    curve.mean - curve.std,
                    curve.mean + curve.std,
                    color=colours[key],
                    alpha=0.2,
                    lw=0,
                )
                handles.setdefault(_colour_key(label), line)
            if r == 0 or columns[task] != columns[tasks[0]]:
                ax.set_title(pretty_camera_set(col), fontsize=10)
            if k == 0:
                ax.set_ylabel(f"{task}\n{metric_label}")
            else:
                ax.tick_params(labelleft=False)
            if data.metric == "success":
                ax.set_ylim(-0.05, 1.05)
            ax.xaxis.set_major_formatter(FuncFormatter(steps_formatter))
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3, lw=0.5)
            if r == len(tasks) - 1 or k >= len(columns[tasks[r + 1]]):  # nothing below
                ax.set_xlabel(data.x_label, fontsize=9)
        if separator and columns[task][0] == ALL and len(columns[task]) > 1:
            bottoms, tops, lefts, rights = gs.get_grid_positions(fig)
            x = (lefts[1] + rights[1]) / 2
            fig.add_artist(
                Line2D(
                    [x, x],
                    [bottoms[r] - 0.02, tops[r] + 0.02],
                    transform=fig.transFigure,
                    color="0.3",
                    ls="--",
                    lw=1.2,
                )
            )
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower center",
        ncol=min(4, len(handles)),
        frameon=False,
        fontsize=9,
    )
    if title is None:
        what = f"{metric_label} vs {data.x_label}"
        title = f"{what[0].upper()}{what[1:]} (mean ± std over seeds)"
    fig.suptitle(title, fontsize=11, y=1 - 0.15 / height, va="top")
    return fig


def save_figure(fig: Figure, out: str | Path) -> list[Path]:
    """Write `fig` to `out` (.png, .pdf or .svg); a .pdf also gets a .png next to it."""
    out = Path(out)
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise ValueError(f"output {out}: allowed suffixes .png, .pdf, .svg")
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out] + ([out.with_suffix(".png")] if out.suffix == ".pdf" else [])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "not compatible with tight_layout" et al.
        for p in paths:
            fig.savefig(p, dpi=150 if p.suffix == ".png" else None)
    return paths


def plot_runs(
    run_dirs: Iterable[str | Path],
    out: str | Path,
    *,
    metric: Metric = "success",
    by_failure: bool = False,
) -> tuple[FigureData, list[Path]]:
    """collect (or collect_failures) + draw + save_figure; ValueError when there is no data."""
    data = (collect_failures if by_failure else collect)(run_dirs, metric)
    if not data.curves:
        what = "rows with a fail_schedule" if by_failure else "evaluations"
        raise ValueError(f"no {what} in the given runs")
    return data, save_figure(draw(data), out)


__all__ = [
    "ALL",
    "MARKERS",
    "METRICS",
    "Curve",
    "Failure",
    "FigureData",
    "Metric",
    "RunInfo",
    "aggregate",
    "collect",
    "collect_failures",
    "column_name",
    "draw",
    "find_runs",
    "load_run",
    "method_label",
    "parse_fail_schedule",
    "plot_runs",
    "pretty_camera_set",
    "save_figure",
    "steps_formatter",
]
