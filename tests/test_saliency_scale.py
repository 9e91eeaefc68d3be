"""Saliency figures say what their colours mean: a colour bar per map row, on the scale drawn."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from mvd.analysis.saliency import SaliencyMap, draw_saliency


def maps() -> tuple[dict[str, np.ndarray], dict[str, SaliencyMap]]:
    rng = np.random.default_rng(0)
    obs = {c: rng.integers(0, 256, (3, 8, 8), dtype=np.uint8) for c in ("a", "b")}
    ramp = np.linspace(0, 1, 64).reshape(8, 8)
    raw = {"a": SaliencyMap(1.6 * ramp, 0.2 * ramp), "b": SaliencyMap(0.4 * ramp, 0.1 * ramp)}
    return obs, raw


def colour_bars(fig: Figure) -> list[tuple[float, float, str]]:
    bars = [child for ax in fig.axes for child in ax.child_axes]
    return [(*b.get_ylim(), b.get_ylabel()) for b in bars]


def test_row_scale_is_raw_and_shared_across_the_cameras() -> None:
    obs, raw = maps()
    fig = draw_saliency(obs, raw, scale="row")
    assert len(fig.axes) == 6  # images, shared, private x 2 cameras; bars are insets
    (s0, s1, s_label), (p0, p1, _) = colour_bars(fig)
    assert (s0, s1) == (0.0, pytest.approx(1.6)) and (p0, p1) == (0.0, pytest.approx(0.2))
    assert "IG" in s_label
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert "max 1.6" in texts and "max 0.4" in texts


def test_panel_scale_is_0_to_1_of_each_panels_maximum() -> None:
    obs, raw = maps()
    fig = draw_saliency(obs, raw, scale="panel")
    for lo, hi, label in colour_bars(fig):
        assert (lo, hi) == (0.0, 1.0) and "max" in label
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert "max 1.6" in texts  # the raw maximum is still printed
    with pytest.raises(ValueError, match="scale"):
        draw_saliency(obs, raw, scale="log")  # type: ignore[arg-type]
