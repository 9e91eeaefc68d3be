"""Policy saliency maps through the shared and the private representation (the paper's appendix
"Representation analysis", Figure 9).

The design in full: docs/design/mvd.analysis.saliency.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray
from torch import Tensor, nn

from mvd.agents import Agent, Policy, make_agent
from mvd.config import RunConfig
from mvd.nets import Actor
from mvd.types import ObsSpec

Mode = Literal["weighted", "direct"]
MODES: tuple[Mode, ...] = ("weighted", "direct")
NOISE_STD = 0.1
"""SmoothGrad noise std on [0, 1] pixels."""


class SaliencyMap(NamedTuple):
    """(H, W) maps of one camera; `private` is None for a representation without one."""

    shared: NDArray[np.float64]
    private: NDArray[np.float64] | None


class _Parts(NamedTuple):
    spec: ObsSpec
    shared: nn.Module
    private: nn.Module | None
    actor: Actor


def _parts(model: Agent | Policy) -> _Parts:
    if isinstance(model, Agent):
        encoders, actor = model.state.encoders, model.state.actor
    elif isinstance(model, Policy):
        encoders, actor = model.encoders, model.actor
    else:
        raise TypeError(f"saliency needs an Agent or a Policy, got {type(model).__name__}")
    if "shared" not in encoders:
        raise ValueError(
            f"agent.method={model.cfg.method!r} has no shared/private encoders: saliency works "
            "for mvd, randomised, mvd_shared_only and single"
        )
    private = encoders["private"] if "private" in encoders else None  # noqa: SIM401 (no .get)
    return _Parts(model.spec, encoders["shared"], private, actor)


def _attribute(
    forward: Callable[[Tensor], Tensor],
    x_1CHW: Tensor,
    outputs: int,
    *,
    ig_steps: int,
    nt_samples: int,
    noise: bool = True,
    baseline: Tensor | None = None,
) -> Tensor:
    """Attributions (outputs, *x.shape[1:]) of each output dim of `forward` at x: one captum
    call with x repeated per output dim (target k for copy k)."""
    from captum.attr import IntegratedGradients, NoiseTunnel

    xs = x_1CHW.expand(outputs, *x_1CHW.shape[1:]).contiguous()
    base = torch.zeros_like(xs) if baseline is None else baseline.expand_as(xs).contiguous()
    ig = IntegratedGradients(forward)
    kw = {"baselines": base, "target": list(range(outputs)), "n_steps": ig_steps}
    batch = max(256, len(xs) * (nt_samples if noise else 1))  # (copy, IG step) rows a pass
    if not noise:
        attr = ig.attribute(xs, internal_batch_size=batch, **kw)
    else:
        attr = NoiseTunnel(ig).attribute(
            xs,
            nt_type="smoothgrad_sq",
            nt_samples=nt_samples,
            stdevs=NOISE_STD,
            internal_batch_size=batch,
            **kw,
        )
    assert isinstance(attr, Tensor) and attr.shape == xs.shape, type(attr)
    return attr.detach()


def raw_saliency(
    model: Agent | Policy,
    obs: Mapping[str, np.ndarray],
    cameras: Sequence[str] | None = None,
    *,
    mode: Mode = "weighted",
    ig_steps: int = 32,
    nt_samples: int = 5,
    seed: int = 0,
) -> dict[str, SaliencyMap]:
    """Unnormalised (H, W) saliency of each camera (see the module docstring)."""
    parts, cams = _checked(model, obs, cameras, mode)
    spec = parts.spec
    device = next(parts.actor.parameters()).device
    proprio_1P = None
    if spec.proprio_dim:
        proprio_1P = torch.as_tensor(np.asarray(obs["proprio"], np.float32), device=device)
        proprio_1P = proprio_1P.view(1, -1)

    def act(z_BZ: Tensor) -> Tensor:
        if proprio_1P is not None:
            z_BZ = torch.cat([z_BZ, proprio_1P.expand(len(z_BZ), -1)], dim=-1)
        return torch.tanh(parts.actor(z_BZ)[0])

    out: dict[str, SaliencyMap] = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for cam in cams:
            img = np.asarray(obs[cam])
            x = torch.as_tensor(img.copy(), device=device).float().div(255.0).unsqueeze(0)
            shared, private = _camera_saliency(
                parts, act, x, mode=mode, ig_steps=ig_steps, nt_samples=nt_samples
            )
            out[cam] = SaliencyMap(
                shared.double().cpu().numpy(),
                None if private is None else private.double().cpu().numpy(),
            )
    return out


def _checked(
    model: Agent | Policy,
    obs: Mapping[str, np.ndarray],
    cameras: Sequence[str] | None,
    mode: str,
) -> tuple[_Parts, list[str]]:
    """The model's parts and the cameras to map, or ValueError naming what is wrong."""
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is invalid: allowed one of {', '.join(MODES)}")
    parts = _parts(model)
    spec = parts.spec
    cams = list(spec.cameras if cameras is None else cameras)
    unknown = [c for c in cams if c not in spec.cameras or c not in obs]
    if unknown:
        raise ValueError(f"camera(s) {unknown} not in the policy's cameras {spec.cameras} and obs")
    return parts, cams


class SaliencyCost(NamedTuple):
    """What `raw_saliency` will cost, from a probe on this machine."""

    passes: int
    """Image rows through an encoder, forward and backward (the policy MLP's left out)."""
    seconds: float
    pass_s: float
    """Seconds per pass, as the probe timed them."""
    probed: int
    """Rows the probe timed (one batch, after an untimed one)."""


def saliency_cost(
    model: Agent | Policy,
    obs: Mapping[str, np.ndarray],
    cameras: Sequence[str] | None = None,
    *,
    mode: Mode = "weighted",
    ig_steps: int = 32,
    nt_samples: int = 5,
    probe_rows: int = 128,
) -> SaliencyCost:
    """Count `raw_saliency`'s encoder passes (per camera and representation: each of its D
    dims, 'direct': each action dim, x IG steps x noise samples) and time them: one encoder's
    forward and backward on `probe_rows` copies of the first camera's image. ~0.1-1 s."""
    parts, cams = _checked(model, obs, cameras, mode)
    encoders = [e for e in (parts.shared, parts.private) if e is not None]
    device = next(parts.actor.parameters()).device
    img = torch.as_tensor(np.asarray(obs[cams[0]]).copy(), device=device).float().unsqueeze(0)
    with torch.no_grad():
        dims = int(parts.shared(img).shape[1])
    targets = dims if mode == "weighted" else parts.spec.action_dim
    passes = len(cams) * len(encoders) * targets * ig_steps * nt_samples
    x = img.expand(probe_rows, *img.shape[1:]).clone().requires_grad_(True)
    took = 0.0
    for _ in range(2):  # the first warms the kernels up
        t0 = time.perf_counter()
        # gradients to the pixels only, as captum takes them: no parameter's .grad is touched
        torch.autograd.grad(parts.shared(x).sum(), x)
        took = time.perf_counter() - t0
    pass_s = took / probe_rows
    return SaliencyCost(passes, passes * pass_s, pass_s, probe_rows)


def _camera_saliency(
    parts: _Parts,
    act: Callable[[Tensor], Tensor],
    x: Tensor,
    *,
    mode: Mode,
    ig_steps: int,
    nt_samples: int,
) -> tuple[Tensor, Tensor | None]:
    """(H, W) shared and private maps of one camera's image x (1, C, H, W) in [0, 1]."""
    A = parts.spec.action_dim
    encoders = [parts.shared, parts.private]
    with torch.no_grad():
        feats = [None if e is None else e(x * 255.0) for e in encoders]  # s, p: (1, D)
        blacks = [None if e is None else e(torch.zeros_like(x)) for e in encoders]
    maps: list[Tensor | None] = []
    if mode == "weighted":
        z = torch.cat([f for f in feats if f is not None], dim=-1)
        z_black = torch.cat([b for b in blacks if b is not None], dim=-1)
        w_Z = (
            _attribute(act, z, A, ig_steps=ig_steps, nt_samples=1, noise=False, baseline=z_black)
            .abs()
            .sum(0)
        )
        offset = 0
        for enc, f in zip(encoders, feats, strict=True):
            if enc is None or f is None:
                maps.append(None)
                continue
            w_D = w_Z[offset : offset + f.shape[1]]
            offset += f.shape[1]
            attr_DCHW = _attribute(
                _pixels(enc), x, len(w_D), ig_steps=ig_steps, nt_samples=nt_samples
            )
            maps.append(torch.einsum("d,dchw->hw", w_D, attr_DCHW.abs()))
    else:
        for k, enc in enumerate(encoders):
            if enc is None:
                maps.append(None)
                continue
            forward = _through(act, enc, feats, k)
            attr_ACHW = _attribute(forward, x, A, ig_steps=ig_steps, nt_samples=nt_samples)
            maps.append(attr_ACHW.abs().sum((0, 1)))
    shared, private = maps
    assert shared is not None
    return shared, private


def _pixels(encoder: nn.Module) -> Callable[[Tensor], Tensor]:
    """An encoder as a function of [0, 1] pixels (the encoders take [0, 255])."""
    return lambda x01: encoder(x01 * 255.0)


def _through(
    act: Callable[[Tensor], Tensor],
    encoder: nn.Module,
    feats: Sequence[Tensor | None],
    k: int,
) -> Callable[[Tensor], Tensor]:
    """The policy output as a function of the image through part k of z, the others held fixed."""

    def forward(x01: Tensor) -> Tensor:
        z = [
            encoder(x01 * 255.0) if i == k else f.expand(len(x01), -1)
            for i, f in enumerate(feats)
            if f is not None
        ]
        return act(torch.cat(z, dim=-1))

    return forward


def normalise(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale a non-negative map to [0, 1] by its maximum (all zeros stays zeros)."""
    top = float(m.max()) if m.size else 0.0
    return m / top if top > 0 else np.zeros_like(m)


def saliency_maps(
    model: Agent | Policy,
    obs: Mapping[str, np.ndarray],
    cameras: Sequence[str] | None = None,
    *,
    mode: Mode = "weighted",
    ig_steps: int = 32,
    nt_samples: int = 5,
    seed: int = 0,
) -> dict[str, SaliencyMap]:
    """{camera: (shared_HW, private_HW)}, each normalised to [0, 1] per camera."""
    raw = raw_saliency(
        model, obs, cameras, mode=mode, ig_steps=ig_steps, nt_samples=nt_samples, seed=seed
    )
    return {
        c: SaliencyMap(normalise(m.shared), None if m.private is None else normalise(m.private))
        for c, m in raw.items()
    }


# -- from a checkpoint ---------------------------------------------------------------------------


def checkpoint_config(state: Mapping[str, object], config_json: Path) -> RunConfig | None:
    """The run config a learner checkpoint was written under: its own copy, else the run's
    `config_json` beside it (None: neither)."""
    from mvd.config import load_config_file

    saved = state.get("config")
    if isinstance(saved, dict):
        return RunConfig.from_dict(saved)
    if config_json.is_file():
        return RunConfig.from_dict(load_config_file(config_json))
    return None


def agent_from_state(state: Mapping[str, object], cfg: RunConfig, spec: ObsSpec) -> Agent:
    """A CPU agent holding a learner checkpoint's weights (``state["agent"]``)."""
    agent_cfg = replace(cfg.agent, device="cpu", threads=0)
    agent = make_agent(agent_cfg, spec, seed=cfg.seed)
    agent_state = state["agent"]
    if not isinstance(agent_state, dict):
        raise ValueError("checkpoint has no agent state")
    agent.load_state_dict(agent_state)
    return agent


def observe(
    cfg: RunConfig, *, steps: int = 5, seed: int = 0
) -> tuple[dict[str, np.ndarray], ObsSpec]:
    """An observation of the run's env after `steps` seeded random actions, and its ObsSpec."""
    from mvd.envs import make_from_config, obs_spec

    env = make_from_config(cfg.env, seed=seed, task_seed=cfg.seed)
    try:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        for _ in range(steps):
            obs, *_ = env.step(env.action_space.sample())
        return {k: np.asarray(v).copy() for k, v in obs.items()}, obs_spec(env)
    finally:
        env.close()


# -- drawing -------------------------------------------------------------------------------------


def _frame(img_CHW: np.ndarray) -> np.ndarray:
    """The newest RGB frame of a stacked (3 * k, H, W) image, as (H, W, 3)."""
    return np.asarray(img_CHW[-3:]).transpose(1, 2, 0)


Scale = Literal["row", "panel"]
SCALES: tuple[Scale, ...] = ("row", "panel")
UNITS = "Σ|IG| over channels"
"""What a raw map's values are: attributions (IG + SmoothGrad²) summed over channels."""


def draw_saliency(
    obs: Mapping[str, np.ndarray],
    raw: Mapping[str, SaliencyMap],
    *,
    title: str = "",
    scale: Scale = "row",
) -> Figure:
    """The paper's layout: rows images | shared | private, one column per camera, each map over
    the dimmed grey image, with a colour bar per row that says what the colours mean.

    scale="row": the maps in raw attribution units, one colour scale per row (shared, private)
    from 0 to that row's maximum over the cameras, so that cameras compare. scale="panel": each
    map divided by its own maximum (the paper's per-camera normalisation), the colour bar in
    [0, 1] of the panel's maximum. Either way each panel prints its raw maximum."""
    if scale not in SCALES:
        raise ValueError(f"scale={scale!r} is invalid: allowed one of {', '.join(SCALES)}")
    cams = list(raw)
    rows = [("Images", None), ("Shared", 0)]
    if any(m.private is not None for m in raw.values()):
        rows.append(("Private", 1))
    fig = Figure(figsize=(2.3 * len(cams) + 1.4, 2.3 * len(rows) + 0.6), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), len(cams), squeeze=False)
    top: dict[int, float] = {}  # row scale="row": the maximum over the cameras
    for _, which in rows[1:]:
        assert which is not None
        parts = [m[which] for m in raw.values()]
        top[which] = max((float(p.max()) for p in parts if p is not None), default=0.0)
    shown: dict[int, Any] = {}
    for k, cam in enumerate(cams):
        rgb = _frame(obs[cam])
        grey = rgb.mean(axis=-1) / 255.0
        for r, (name, which) in enumerate(rows):
            ax = axes[r][k]
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_ylabel(name, fontsize=11)
            if r == 0:
                ax.set_title(cam.replace("_", " "), fontsize=10)
            if which is None:
                ax.imshow(rgb)
                continue
            m = raw[cam][which]
            if m is None:
                ax.set_axis_off()
                continue
            ax.imshow(grey, cmap="gray", vmin=0, vmax=2.5)  # dimmed: the map dominates
            if scale == "row":
                vmax = top[which] if top[which] > 0 else 1.0
                shown[r] = ax.imshow(m, cmap="inferno", vmin=0, vmax=vmax, alpha=0.75)
            else:
                shown[r] = ax.imshow(normalise(m), cmap="inferno", vmin=0, vmax=1, alpha=0.75)
            ax.text(
                0.02,
                0.02,
                f"max {m.max():.2g}",
                transform=ax.transAxes,
                fontsize=7,
                color="white",
                va="bottom",
            )
    for r, mappable in shown.items():
        # an inset of the row's last panel, so that fig.axes stays one axes per panel
        cax = axes[r][-1].inset_axes((1.06, 0.0, 0.07, 1.0))
        bar = fig.colorbar(mappable, cax=cax)
        bar.ax.tick_params(labelsize=7)
        bar.set_label(UNITS if scale == "row" else "÷ panel max", fontsize=7)
    what = f"raw {UNITS}, one scale per row" if scale == "row" else "each panel ÷ its max (raw max)"
    fig.suptitle(title or "Policy saliency (IG + SmoothGrad²)", fontsize=10)
    note = f"colour: {what}; 'max': the panel's raw maximum"
    fig.text(0.5, 0.005, note, ha="center", fontsize=7)
    fig.tight_layout(rect=(0.0, 0.03, 0.9, 0.97))
    return fig


__all__ = [
    "MODES",
    "SCALES",
    "Mode",
    "SaliencyCost",
    "SaliencyMap",
    "Scale",
    "agent_from_state",
    "checkpoint_config",
    "draw_saliency",
    "normalise",
    "observe",
    "raw_saliency",
    "saliency_cost",
    "saliency_maps",
]
