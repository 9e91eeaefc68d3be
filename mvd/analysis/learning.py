"""What the learner itself says about learning: its losses and SAC's own numbers against env
steps, from a run's progress.csv.

The design in full: docs/design/mvd.analysis.learning.md.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter
from numpy.typing import NDArray

from mvd.analysis.plot import steps_formatter
from mvd.runlog import PROGRESS_COLUMNS, CsvLog, finite_value

QUANTITIES: dict[str, str] = {
    "critic_loss": "critic loss (TD, both Qs)",
    "q": "Q1 on the batch (mean)",
    "actor_loss": "actor loss",
    "alpha": "α (temperature)",
    "entropy": "policy entropy (−log π)",
    "recon_loss": "reconstruction MSE",
    "mvd_shared": "MVD shared InfoNCE",
    "mvd_private": "MVD private InfoNCE",
    "vib_kl": "VIB KL",
}
"""progress.csv column -> panel title, in panel order."""
LOG_SCALE = frozenset({"critic_loss", "alpha", "recon_loss"})
"""Quantities that move by orders of magnitude: drawn on a log axis when all values are > 0."""


@dataclass(frozen=True)
class Series:
    """One quantity of one run, binned by env steps."""

    steps: NDArray[np.int64]
    """Bin starts (env steps), ascending."""
    mean: NDArray[np.float64]
    rows: NDArray[np.int64]
    """progress.csv rows averaged in each bin."""


def learning_series(progress_csv: Path, bin_width: int) -> dict[str, Series]:
    """column -> binned `Series` for each of `QUANTITIES` that the file has a finite value of;
    {} for a missing file. A half-written or foreign row is skipped."""
    if bin_width < 1:
        raise ValueError(f"bin_width {bin_width}: must be >= 1 env step")
    if not progress_csv.is_file():
        return {}
    sums: dict[str, dict[int, list[float]]] = {q: {} for q in QUANTITIES}
    for row in CsvLog(progress_csv, PROGRESS_COLUMNS).read():
        step, updates = finite_value(row, "env_steps"), finite_value(row, "updates")
        if step is None or not updates:
            continue
        b = int(step) // bin_width * bin_width
        for q, bins in sums.items():
            if (v := finite_value(row, q)) is not None:
                bins.setdefault(b, []).append(v)
    out = {}
    for q, bins in sums.items():
        if bins:
            keys = sorted(bins)
            out[q] = Series(
                np.array(keys, dtype=np.int64),
                np.array([sum(bins[k]) / len(bins[k]) for k in keys], dtype=np.float64),
                np.array([len(bins[k]) for k in keys], dtype=np.int64),
            )
    return out


def first_and_latest(series: Mapping[str, Series]) -> dict[str, tuple[float, float]]:
    """column -> (the first bin's mean, the latest bin's mean)."""
    return {q: (float(s.mean[0]), float(s.mean[-1])) for q, s in series.items()}


def draw_learning(
    runs: Mapping[str, Mapping[str, Series]],
    *,
    title: str | None = None,
    target_entropy: Mapping[str, float] | None = None,
) -> Figure:
    """One panel per quantity that any of `runs` (label -> its series) has, a line per run
    (``ax.lines``: the runs' lines in `runs` order, then the dashed target-entropy lines that
    `target_entropy` (label -> -|A|) gives for the entropy panel)."""
    shown = [q for q in QUANTITIES if any(q in s for s in runs.values())]
    if not shown:
        raise ValueError("nothing to draw: no logged losses in the given runs")
    ncols = min(4, len(shown))
    nrows = math.ceil(len(shown) / ncols)
    width, height = 3.2 * ncols + 0.4, 2.5 * nrows + 1.0
    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(
        nrows,
        ncols,
        left=0.5 / width,
        right=1 - 0.15 / width,
        bottom=0.9 / height,
        top=1 - 0.55 / height,
        wspace=0.3,
        hspace=0.55,
    )
    colours = {label: f"C{i % 10}" for i, label in enumerate(runs)}
    handles: dict[str, Line2D] = {}
    first: Axes | None = None
    for i, q in enumerate(shown):
        ax = fig.add_subplot(gs[i // ncols, i % ncols], sharex=first)  # one step axis for all
        first = first or ax
        positive = True
        for label, series in runs.items():
            if q not in series:
                continue
            s = series[q]
            (line,) = ax.plot(s.steps, s.mean, color=colours[label], lw=1.3, label=label)
            handles.setdefault(label, line)
            positive = positive and bool((s.mean > 0).all())
        if q == "entropy" and target_entropy:
            for label, t in target_entropy.items():
                if label in runs and q in runs[label]:
                    ax.axhline(t, color=colours[label], ls="--", lw=0.9)
        if q in LOG_SCALE and positive:
            ax.set_yscale("log")
        ax.set_title(QUANTITIES[q], fontsize=9)
        ax.xaxis.set_major_formatter(FuncFormatter(steps_formatter))
        ax.tick_params(which="both", labelsize=7)
        ax.grid(alpha=0.3, lw=0.5)
        if i // ncols == nrows - 1 or i + ncols >= len(shown):
            ax.set_xlabel("environment steps", fontsize=8)
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower center",
        ncol=min(3, len(handles)),
        frameon=False,
        fontsize=8,
    )
    fig.suptitle(title or "Learner diagnostics vs env steps", fontsize=11)
    return fig


def save(fig: Figure, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(out, dpi=130)
    return out


__all__ = [
    "LOG_SCALE",
    "QUANTITIES",
    "Series",
    "draw_learning",
    "first_and_latest",
    "learning_series",
    "save",
]
