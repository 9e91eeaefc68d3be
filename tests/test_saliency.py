"""Saliency maps of a tiny trained checkpoint: shapes, ranges, shared vs private, the CLI."""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

import numpy as np
import pytest
from cluster_helpers import cli_here

from deploy.serial import run_serial
from mvd.agents import Policy
from mvd.analysis.saliency import (
    MODES,
    agent_from_state,
    draw_saliency,
    observe,
    raw_saliency,
    saliency_cost,
    saliency_maps,
)
from mvd.checkpoint import list_checkpoints, load_checkpoint
from mvd.config import RunConfig, preset
from mvd.types import ObsSpec


class _Fast(TypedDict):
    ig_steps: int
    nt_samples: int


FAST: _Fast = {"ig_steps": 6, "nt_samples": 5}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunConfig, Path]:
    root = tmp_path_factory.mktemp("saliency")
    cfg = preset(
        "smoke",
        runs_dir=str(root),
        run_id="sal",
        total_steps=150,
        learner={"init_steps": 50},
        evaluator={"camera_sets": ("none",)},
    )
    run_serial(cfg, show_progress=False)
    return cfg, list_checkpoints(root / "sal" / "checkpoints")[-1]


@pytest.mark.parametrize("mode", MODES)
def test_maps_have_the_image_shape_are_in_0_1_and_differ(
    trained: tuple[RunConfig, Path], mode: str
) -> None:
    cfg, ckpt = trained
    obs, spec = observe(cfg, steps=3, seed=0)
    agent = agent_from_state(load_checkpoint(ckpt), cfg, spec)
    maps = saliency_maps(agent, obs, mode=mode, **FAST)  # type: ignore[arg-type]
    assert list(maps) == list(spec.cameras)
    for cam, m in maps.items():
        assert m.private is not None
        for part in (m.shared, m.private):
            assert part.shape == spec.image_shape[1:], cam
            assert part.min() >= 0.0 and np.isclose(part.max(), 1.0)
        assert not np.allclose(m.shared, m.private), cam


def test_policy_gives_the_agents_maps_and_a_seed_repeats(trained: tuple[RunConfig, Path]) -> None:
    cfg, ckpt = trained
    obs, spec = observe(cfg, steps=3, seed=1)
    agent = agent_from_state(load_checkpoint(ckpt), cfg, spec)
    policy = Policy(cfg.agent, spec, seed=cfg.seed)
    policy.load_tensors(agent.policy_tensors())
    a = raw_saliency(agent, obs, ["cam_b"], seed=3, **FAST)
    b = raw_saliency(policy, obs, ["cam_b"], seed=3, **FAST)
    assert list(a) == ["cam_b"]
    np.testing.assert_allclose(a["cam_b"].shared, b["cam_b"].shared, rtol=1e-4, atol=1e-8)
    a_private, b_private = a["cam_b"].private, b["cam_b"].private
    assert a_private is not None and b_private is not None
    np.testing.assert_allclose(a_private, b_private, rtol=1e-4, atol=1e-8)
    fig = draw_saliency(obs, a)
    assert len(fig.axes) == 3  # images, shared, private for one camera


def test_shared_only_has_no_private_map_and_vib_is_refused() -> None:
    spec = ObsSpec(("cam_a", "cam_b"), (3, 16, 16), 2, 0)
    rng = np.random.default_rng(0)
    obs = {c: rng.integers(0, 256, (3, 16, 16), dtype=np.uint8) for c in spec.cameras}
    shared_only = preset("smoke", agent={"method": "mvd_shared_only"}).agent
    maps = saliency_maps(Policy(shared_only, spec, seed=0), obs, mode="direct", **FAST)
    assert all(m.private is None and m.shared.shape == (16, 16) for m in maps.values())
    vib = preset("smoke", agent={"method": "vib"}).agent
    with pytest.raises(ValueError, match="vib"):
        saliency_maps(Policy(vib, spec, seed=0), obs)


def test_saliency_cost_counts_every_encoder_pass_and_times_one_batch(
    trained: tuple[RunConfig, Path],
) -> None:
    cfg, ckpt = trained
    obs, spec = observe(cfg, steps=3, seed=0)
    agent = agent_from_state(load_checkpoint(ckpt), cfg, spec)
    dims = cfg.agent.feature_dim
    # each camera's shared and private encoders, per representation dim (weighted) or action
    # dim (direct), per IG step and noise sample
    weighted = saliency_cost(agent, obs, ["cam_b"], ig_steps=4, nt_samples=2, probe_rows=8)
    assert (weighted.passes, weighted.probed) == (1 * 2 * dims * 4 * 2, 8)
    assert weighted.pass_s > 0 and weighted.seconds == weighted.passes * weighted.pass_s
    encoder = agent.state.encoders["shared"]
    assert all(p.grad is None for p in encoder.parameters())  # the probe leaves no gradients
    direct = saliency_cost(agent, obs, mode="direct", ig_steps=4, nt_samples=2)
    assert direct.passes == 2 * 2 * spec.action_dim * 4 * 2
    with pytest.raises(ValueError, match="cam_z"):
        saliency_cost(agent, obs, ["cam_z"])


def test_cli_saliency(trained: tuple[RunConfig, Path], tmp_path: Path) -> None:
    _, ckpt = trained
    out = tmp_path / "s.png"
    args = ["--out", str(out), "--ig-steps", "4", "--mode", "direct"]
    done = cli_here("saliency", str(ckpt.parent.parent), *args)
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > 1000 and "cam_a: shared max" in done.stdout
    assert " image passes through an encoder (forward and backward); about " in done.stderr
    bad = cli_here("saliency", str(ckpt), "--mode", "lime")
    assert bad.returncode == 2 and "--mode" in bad.stderr and "weighted" in bad.stderr
