"""The paper's figure from run folders: the numbers behind the lines, the layout, the CLI."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cluster_helpers import cli_here
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from mvd.analysis.plot import (
    ALL,
    MARKERS,
    Curve,
    FigureData,
    aggregate,
    collect,
    collect_failures,
    draw,
    method_label,
    parse_fail_schedule,
    save_figure,
)
from mvd.config import preset, save_config, train_cameras
from mvd.runlog import EVAL_COLUMNS, CsvLog

EVERY = 5000
PANDA = ("first_person", "third_person_front", "third_person_side")


def truth(kind: str, column: str, seed: int, k: int) -> float:
    """The synthetic success rate of evaluation k: distinct per method, column and seed."""
    base = {"mvd": 0.5, "vib": 0.3, "single": 0.2, "mvd_ref": 0.4}[kind]
    return min(1.0, base + 0.04 * k + 0.05 * seed + (0.01 if column != "all" else 0.0))


def make_run(
    root: Path,
    name: str,
    *,
    kind: str = "mvd",
    seed: int = 0,
    task: str = "panda-reach",
    evals: int = 5,
    fail: str = "",
    **over: Any,
) -> Path:
    cfg = preset(
        task,
        run_id=name,
        runs_dir=str(root),
        seed=seed,
        agent={"method": kind.removesuffix("_ref"), **over.pop("agent", {})},
        evaluator={"eval_every": EVERY, **over.pop("evaluator", {})},
        **over,
    )
    path = root / name
    path.mkdir(parents=True)
    save_config(cfg, path / "config.json")
    log = CsvLog(path / "eval.csv", EVAL_COLUMNS)
    cams = train_cameras(cfg)
    sets = ["all", *cams] if len(cams) > 1 else list(cams)
    sets += [s for s in cfg.evaluator.camera_sets if "+" in s]
    for k in range(evals):
        step = k * EVERY + 7 * seed + (k % 2) * 30  # seeds evaluate at slightly different steps
        for cs in sets:
            col = "all" if cs == "all" else cs
            log.append(
                {
                    "time": 0.0,
                    "env_step": step,
                    "policy_version": k,
                    "camera_set": cs,
                    "episodes": 20,
                    "mean_return": -10.0 + k,
                    "std_return": 1.0,
                    "success_rate": truth(kind, col, seed, k),
                    "any_success_rate": 1.0,
                    "fail_schedule": fail,
                    "wall_s": 1.0,
                    "evaluator": "test",
                }
            )
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Path]]:
    root = tmp_path_factory.mktemp("runs")
    out: dict[str, list[Path]] = {"mvd": [], "vib": [], "single": [], "mvd_ref": [], "soccer": []}
    for s in range(3):
        out["mvd"].append(make_run(root, f"mvd-s{s}", seed=s))
    for s in range(2):
        out["vib"].append(
            make_run(
                root,
                f"vib-s{s}",
                kind="vib",
                seed=s,
                evaluator={"camera_sets": ("all", "each", "first_person+third_person_side")},
            )
        )
        out["single"].append(
            make_run(
                root, f"single-s{s}", kind="single", seed=s, env={"cameras": ("first_person",)}
            )
        )
    out["mvd_ref"].append(
        make_run(root, "mvd-ref-s0", kind="mvd_ref", agent={"mvd": {"variant": "reference"}})
    )
    out["soccer"].append(make_run(root, "soccer-s0", task="metaworld-soccer", evals=3))
    return out


def separators(fig: Figure) -> list[Line2D]:
    return [a for a in fig.artists if isinstance(a, Line2D)]


def all_runs(runs: dict[str, list[Path]]) -> list[Path]:
    return [p for v in runs.values() for p in v]


def test_means_and_std_over_seeds_match_the_inputs(runs: dict[str, list[Path]]) -> None:
    data = collect(all_runs(runs))
    for col in ("all", *PANDA):
        c = data.curves[("panda-reach", col, "mvd")]
        assert c.steps.tolist() == [k * EVERY for k in range(5)]  # binned to eval_every
        want = np.array([[truth("mvd", col, s, k) for s in range(3)] for k in range(5)])
        np.testing.assert_allclose(c.mean, want.mean(axis=1))
        np.testing.assert_allclose(c.std, want.std(axis=1))
        assert c.n_seeds.tolist() == [3] * 5 and c.seeds == (0, 1, 2)


def test_single_camera_runs_live_in_their_camera_column(runs: dict[str, list[Path]]) -> None:
    data = collect(all_runs(runs))
    assert "single:first_person" in data.methods("panda-reach", "first_person")
    for col in ("all", "third_person_front", "third_person_side"):
        assert "single:first_person" not in data.methods("panda-reach", col)
    assert data.columns("panda-reach") == ["all", *PANDA, "first_person+third_person_side"]
    assert data.methods("panda-reach", "first_person+third_person_side") == ["vib"]
    assert data.columns("metaworld-soccer") == ["all", "first_person", "third_person"]
    assert data.tasks() == ["panda-reach", "metaworld-soccer"]
    ref = data.curves[("panda-reach", "all", "mvd (reference)")]
    np.testing.assert_allclose(ref.mean, [truth("mvd_ref", "all", 0, k) for k in range(5)])
    np.testing.assert_allclose(ref.std, 0.0)


def test_return_metric_reads_mean_return(runs: dict[str, list[Path]]) -> None:
    c = collect(runs["vib"], "return").curves[("panda-reach", "all", "vib")]
    np.testing.assert_allclose(c.mean, [-10.0 + k for k in range(5)])


def test_ablations_get_distinct_labels() -> None:
    def label(**agent: Any) -> str:
        return method_label(preset("panda-reach", agent=agent))

    assert label() == "mvd"
    assert label(mvd={"variant": "reference"}) == "mvd (reference)"
    assert label(mvd={"similarity": "bilinear"}) == "mvd bilinear"
    assert label(mvd={"shared_negatives": False}) == "mvd -shared neg"
    assert label(mvd={"private_negatives": False}) == "mvd -private neg"
    assert label(mvd={"temperature": 0.2}) == "mvd temperature=0.2"
    assert label(method="vib", mvd={"variant": "reference"}) == "vib"  # no MVD loss: no suffix
    assert label(base="drq") == "mvd (drq)"
    assert method_label(preset("metaworld-soccer")) == "mvd"  # drq is that preset's base
    sub = preset("panda-reach", env={"cameras": ("first_person", "third_person_side")})
    assert method_label(sub) == "mvd [first_person+third_person_side]"
    single = preset("panda-reach", agent={"method": "single"}, env={"cameras": ("first_person",)})
    assert method_label(single) == "single:first_person"


def test_aggregate_aligns_seeds_on_the_union_of_bins() -> None:
    c = aggregate({0: [(0, 0.0), (1010, 1.0), (2005, 2.0)], 1: [(3, 1.0), (1001, 3.0)]}, 1000)
    assert c.steps.tolist() == [0, 1000, 2000]
    np.testing.assert_allclose(c.mean, [0.5, 2.0, 2.0])
    np.testing.assert_allclose(c.std, [0.5, 1.0, 0.0])
    assert c.n_seeds.tolist() == [2, 2, 1]
    # two evaluations of one seed in one bin are averaged before the mean over seeds
    c = aggregate({0: [(0, 0.0), (10, 1.0)], 1: [(5, 1.5)]}, 100)
    np.testing.assert_allclose(c.mean, [1.0])


def test_figure_has_one_axis_per_task_and_camera_set(runs: dict[str, list[Path]]) -> None:
    data = collect(all_runs(runs))
    fig = draw(data)
    cells = [(t, c) for t in data.tasks() for c in data.columns(t)]
    assert len(fig.axes) == len(cells) == 5 + 3
    for ax, (task, col) in zip(fig.axes, cells, strict=True):
        labels = [ln.get_label() for ln in ax.lines]
        assert labels == data.methods(task, col)
        for line in ax.lines:
            curve = data.curves[(task, col, str(line.get_label()))]
            np.testing.assert_allclose(np.asarray(line.get_xdata(), float), curve.steps)
            np.testing.assert_allclose(np.asarray(line.get_ydata(), float), curve.mean)
        assert len(ax.collections) == len(ax.lines)  # one std band per line
    assert fig.axes[0].get_title() == "all cameras"
    assert fig.axes[2].get_title() == "third-person (front)"
    assert fig.axes[4].get_title() == "first-person + third-person (side)"
    assert "panda-reach" in fig.axes[0].get_ylabel()
    seps = separators(fig)
    assert len(seps) == 2  # the dashed "all | single cameras" separator of each row
    assert all(ln.get_linestyle() == "--" for ln in seps)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[0] == "mvd" and "single camera" in legend and "mvd (reference)" in legend


def test_a_rows_axes_share_one_step_axis() -> None:
    # the study's case: a short MVD run in every column, a long single-camera run in one
    steps = np.arange(0, 40 * EVERY, EVERY)
    long = Curve(steps, np.ones(40), np.zeros(40), np.ones(40, np.int64), (0,))
    short = Curve(steps[:4], np.zeros(4), np.zeros(4), np.ones(4, np.int64), (0,))
    curves = {("panda-reach", c, "mvd"): short for c in (ALL, "first_person", "side")}
    curves[("panda-reach", "first_person", "single:first_person")] = long
    fig = draw(FigureData("success", curves))
    limits = {ax.get_xlim() for ax in fig.axes}
    assert len(limits) == 1 and max(limits.pop()) >= steps[-1]


def test_pdf_output_writes_png_too(runs: dict[str, list[Path]], tmp_path: Path) -> None:
    paths = save_figure(draw(collect(runs["mvd"])), tmp_path / "fig.pdf")
    assert paths == [tmp_path / "fig.pdf", tmp_path / "fig.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_by_failure_uses_the_latest_evaluation_per_schedule(tmp_path: Path) -> None:
    assert parse_fail_schedule("first_person@25") == (("first_person",), 25, None)
    assert parse_fail_schedule("a@30, b+c@10-20") == (("b", "c", "a"), 10, 10)
    for bad in ("first_person", "random:p=0.02,seed=3"):
        with pytest.raises(ValueError):
            parse_fail_schedule(bad)
    for s in range(2):
        for t in (10, 25):
            make_run(tmp_path, f"f{s}-{t}", seed=s, fail=f"first_person@{t}", evals=3)
    make_run(tmp_path, "plain", seed=5)
    make_run(tmp_path, "outage", fail="first_person@10-25", evals=1)
    make_run(tmp_path, "random", fail="random:p=0.1", evals=1)
    data = collect_failures([tmp_path])
    assert data.curves[("panda-reach", "first_person fails for 15", "mvd")].steps.tolist() == [10]
    assert any("random" in n for n in data.notes)
    c = data.curves[("panda-reach", "first_person fails", "mvd")]
    assert c.steps.tolist() == [10, 25]
    # latest evaluation (k = 2) of the "all" camera set, per seed
    want = [truth("mvd", "all", s, 2) for s in range(2)]
    np.testing.assert_allclose(c.mean, [np.mean(want)] * 2)
    assert ("panda-reach", "first_person | first_person fails", "mvd") in data.curves
    assert not collect_failures([tmp_path / "plain"]).curves
    assert not separators(draw(data))  # no separator in the failure view


def marked(line: Line2D) -> list[float]:
    """The x of the points `line` draws a marker on (markevery = (start, step))."""
    start, step = line.get_markevery()  # type: ignore[misc]
    return list(np.asarray(line.get_xdata())[start::step])


def test_overlapping_curves_keep_their_own_markers_side_by_side() -> None:
    steps = np.arange(0, 40 * EVERY, EVERY)
    same = np.ones(len(steps))  # three methods all at success 1.0: the lines coincide
    curve = Curve(steps, same, np.zeros(len(steps)), np.ones(len(steps), np.int64), (0,))
    methods = ("mvd", "vib", "single:first_person")
    data = FigureData("success", {("panda-reach", "first_person", m): curve for m in methods})
    fig = draw(data)
    (ax,) = fig.axes
    lines = {str(ln.get_label()): ln for ln in ax.lines}
    assert [lines[m].get_marker() for m in methods] == list(MARKERS[:3])  # one each
    at = {m: set(marked(lines[m])) for m in methods}
    for m in methods:
        assert 4 <= len(at[m]) <= 12  # every few points, not every point
    assert not (at["mvd"] & at["vib"]) and not (at["vib"] & at["single:first_person"])
    texts, handles = fig.legends[0].get_texts(), fig.legends[0].legend_handles
    legend = {t.get_text(): h for t, h in zip(texts, handles, strict=True)}
    assert legend["vib"].get_marker() == MARKERS[1]  # type: ignore[union-attr]  # the legend shows the marker too
    # a 3-point curve: every point marked
    short = Curve(steps[:3], same[:3], np.zeros(3), np.ones(3, np.int64), (0,))
    (line,) = draw(FigureData("success", {("panda-reach", ALL, "mvd"): short})).axes[0].lines
    assert len(marked(line)) == 3


def test_each_warning_is_said_once(tmp_path: Path) -> None:
    for s in range(3):
        make_run(tmp_path, f"random-s{s}", seed=s, fail="random:p=0.1", evals=2)
    make_run(tmp_path, "fixed", fail="first_person@10", evals=1)
    data = collect_failures([tmp_path])
    random = [n for n in data.notes if "random" in n]
    assert len(random) == 1, data.notes  # not one per row (2 evaluations x 4 camera sets x 3)
    assert all(f"{tmp_path / f'random-s{s}'}," in random[0] for s in range(2))
    assert random[0].count("random-s") == 3 and random[0].endswith("(24 rows)"), random
    for name in ("empty-a", "empty-b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text((tmp_path / "fixed/config.json").read_text())
    notes = collect([tmp_path]).notes
    empty = [n for n in notes if "no evaluations yet" in n]
    assert len(empty) == 1 and "empty-a" in empty[0] and "empty-b" in empty[0], notes
    out = cli_here("plot", str(tmp_path), "--by-failure", "--out", str(tmp_path / "f.png"))
    assert out.returncode == 0, out.stderr
    assert out.stderr.count("is random") == 1, out.stderr


def test_cli_plot_writes_the_figure(runs: dict[str, list[Path]], tmp_path: Path) -> None:
    root = runs["mvd"][0].parent
    out = cli_here("plot", str(root), "--out", str(tmp_path / "fig.png"))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "fig.png").stat().st_size > 1000
    assert "panda-reach" in out.stdout and "wrote" in out.stdout
    bad = cli_here("plot", str(root), "--metric", "reward")
    assert bad.returncode == 2 and "--metric" in bad.stderr and "success" in bad.stderr
    none = cli_here("plot", str(root), "--by-failure", "--out", str(tmp_path / "f.png"))
    assert none.returncode == 1 and "fail_schedule" in none.stderr
    missing = cli_here("plot", str(tmp_path / "nope"))
    assert missing.returncode == 2 and "RUN_DIRS" in missing.stderr
