"""mvd.analysis.learning: the learner's numbers from progress.csv, binned, and their figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest

from mvd.analysis.learning import QUANTITIES, draw_learning, first_and_latest, learning_series
from mvd.runlog import PROGRESS_COLUMNS, CsvLog


def _progress(path: Path, rows: Sequence[Mapping[str, object]]) -> Path:
    log = CsvLog(path, PROGRESS_COLUMNS)
    for r in rows:
        log.append(r)
    return path


def test_rows_are_averaged_per_env_step_bin_and_missing_values_left_out(tmp_path: Path) -> None:
    path = _progress(
        tmp_path / "progress.csv",
        [
            {"env_steps": 0, "updates": 0, "critic_loss": 9.0},  # before the first update: none
            {"env_steps": 1000, "updates": 1, "critic_loss": 1.0, "q": -1.0, "alpha": 0.1},
            {"env_steps": 1040, "updates": 40, "critic_loss": 3.0, "q": float("nan")},
            {"env_steps": 1100, "updates": 100, "critic_loss": 0.5, "q": -2.0, "alpha": 0.05},
            {"env_steps": 1250, "updates": 250, "critic_loss": 0.25, "q": -3.0},
        ],
    )
    with path.open("a") as f:
        f.write("1,oops\n")  # a half-written row: skipped
    s = learning_series(path, bin_width=100)
    assert s["critic_loss"].steps.tolist() == [1000, 1100, 1200]
    assert s["critic_loss"].mean.tolist() == pytest.approx([2.0, 0.5, 0.25])  # (1 + 3) / 2
    assert s["critic_loss"].rows.tolist() == [2, 1, 1]
    assert s["q"].steps.tolist() == [1000, 1100, 1200]  # the NaN row left out of Q only
    assert s["q"].mean.tolist() == [-1.0, -2.0, -3.0]
    assert s["alpha"].steps.tolist() == [1000, 1100]
    assert "mvd_shared" not in s and "entropy" not in s  # never logged
    assert first_and_latest(s)["critic_loss"] == pytest.approx((2.0, 0.25))
    assert learning_series(tmp_path / "missing.csv", 100) == {}
    with pytest.raises(ValueError, match="bin_width"):
        learning_series(path, 0)


def test_figure_has_a_panel_per_logged_quantity_and_a_line_per_run(tmp_path: Path) -> None:
    a = learning_series(
        _progress(
            tmp_path / "a.csv",
            [
                {
                    "env_steps": 100 * k,
                    "updates": k,
                    "critic_loss": 1 / k,
                    "entropy": 2 - k / 10,
                    "mvd_shared": 5 - k / 10,
                }
                for k in range(1, 11)
            ],
        ),
        200,
    )
    b = learning_series(
        _progress(
            tmp_path / "b.csv",
            [
                {"env_steps": 100 * k, "updates": k, "critic_loss": 2 / k, "entropy": 1.0}
                for k in range(1, 6)
            ],
        ),
        200,
    )
    fig = draw_learning({"mvd": a, "single": b}, target_entropy={"mvd": -3.0, "single": -3.0})
    axes = fig.axes
    titles = [ax.get_title() for ax in axes]
    assert titles == [QUANTITIES[q] for q in ("critic_loss", "entropy", "mvd_shared")]
    critic, entropy, mvd = axes
    assert [ln.get_label() for ln in critic.lines] == ["mvd", "single"]
    assert critic.get_yscale() == "log" and entropy.get_yscale() == "linear"
    want = [2.0, (2 / 2 + 2 / 3) / 2, (2 / 4 + 2 / 5) / 2]  # bins 0 | 200, 300 | 400, 500
    assert np.asarray(critic.lines[1].get_ydata(), float).tolist() == pytest.approx(
        want, rel=1e-5
    )  # CSV: 6 digits
    assert len(entropy.lines) == 4  # two runs + their target lines at -3
    assert np.asarray(entropy.lines[2].get_ydata(), float)[0] == -3.0
    assert [ln.get_label() for ln in mvd.lines] == ["mvd"]
    with pytest.raises(ValueError, match="nothing to draw"):
        draw_learning({"x": {}})


def test_every_panel_shares_the_longest_runs_step_axis(tmp_path: Path) -> None:
    rows = [{"env_steps": 100 * k, "updates": k, "critic_loss": 1.0} for k in range(1, 41)]
    long = learning_series(_progress(tmp_path / "long.csv", rows), 200)
    rows = [{**r, "mvd_shared": 3.0} for r in rows[:8]]  # an MVD run at 800 steps
    short = learning_series(_progress(tmp_path / "short.csv", rows), 200)
    critic, mvd = draw_learning({"single": long, "mvd": short}).axes
    assert mvd.get_title() == QUANTITIES["mvd_shared"]
    assert mvd.get_xlim() == critic.get_xlim() and mvd.get_xlim()[1] >= 4_000


def test_a_vib_learner_logs_its_kl_term_and_an_mvd_one_its_infonce_terms(tmp_path: Path) -> None:
    from actors.actor import Actor
    from learner.core import Learner
    from mvd.config import preset

    for method, logged, absent in (
        ("vib", "vib_kl", "mvd_shared"),
        ("mvd", "mvd_shared", "vib_kl"),
    ):
        cfg = preset(
            "smoke",
            runs_dir=str(tmp_path),
            agent={"method": method},
            learner={"init_steps": 0, "log_every": 1},
        )
        actor = Actor(cfg, 0)
        learner = Learner(cfg, actor.spec)
        while learner.maybe_update() is None:
            if (c := actor.step()) is not None:
                learner.ingest(c)
        row = learner.progress_row(learner.progress_message({}))
        assert np.isfinite(row[logged]) and row[logged] >= 0, (method, row)
        assert np.isnan(row[absent]), (method, row)
        actor.close()
