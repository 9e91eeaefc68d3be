"""Agents: gradient flow, camera sampling, determinism, exact resume, every combo, learning."""

from __future__ import annotations

import hashlib
import io
import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from agent_helpers import CAMS3, TINY, B, make_batch, needs_bf16
from torch import nn

from mvd.agents import Agent, Policy, UpdateStats, make_agent
from mvd.agents.cameras import draw_cameras
from mvd.agents.drq import random_shift
from mvd.agents.state import TARGETS, slim_state
from mvd.config import AgentConfig, ConfigError, MVDConfig, Variant
from mvd.types import Batch, ObsSpec


def tiny(**kw: object) -> AgentConfig:
    mvd = kw.pop("mvd", None)
    cfg = replace(TINY, **kw)  # type: ignore[arg-type]
    return replace(cfg, mvd=mvd) if isinstance(mvd, MVDConfig) else cfg


def spec_for(
    method: str = "mvd", *, proprio: int = 0, stack: int = 1, cameras: tuple[str, ...] = CAMS3
) -> ObsSpec:
    cams = cameras[:1] if method == "single" else cameras
    return ObsSpec(cams, (3 * stack, 16, 16), 2, proprio)


def obs_of(spec: ObsSpec, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, spec.image_shape, dtype=np.uint8) for c in spec.cameras}


def checksum(agent: Agent) -> str:
    h = hashlib.sha256()
    for name, params in sorted(agent.parameter_groups().items()):
        for p in params:
            h.update(name.encode())
            h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# -- every combo ----------------------------------------------------------------------------------

COMBOS = [
    (b, m, MVDConfig())
    for b in ("sac_ae", "drq")
    for m in ("mvd", "mvd_shared_only", "randomised", "single", "vib")
] + [
    ("sac_ae", "mvd", MVDConfig(variant="reference", update_every=2)),
    ("drq", "mvd", MVDConfig(variant="reference", key_tau=0.1)),
    ("sac_ae", "mvd_shared_only", MVDConfig(variant="reference")),
    ("sac_ae", "mvd", MVDConfig(similarity="bilinear")),
    ("drq", "mvd", MVDConfig(similarity="bilinear", variant="reference")),
    ("sac_ae", "mvd", MVDConfig(shared_negatives=False)),
    ("drq", "mvd", MVDConfig(private_negatives=False)),
]


@pytest.mark.parametrize(("base", "method", "mvd"), COMBOS)
def test_every_combo_runs_with_finite_losses(base: str, method: str, mvd: MVDConfig) -> None:
    spec = spec_for(method, proprio=2 if base == "drq" else 0, stack=3 if base == "drq" else 1)
    agent = make_agent(tiny(base=base, method=method, mvd=mvd), spec, seed=0)
    for i in range(3):
        stats = agent.update(make_batch(spec, seed=i))
        assert isinstance(stats, UpdateStats)
        floats = stats.to_floats()
        assert all(math.isfinite(v) for v in floats.values()), floats
    assert agent.step == 3
    assert "critic_loss" in floats and "alpha" in floats
    assert ("recon_loss" in floats) == (base == "sac_ae")
    assert ("mvd_shared" in floats) == method.startswith("mvd")
    assert ("vib_kl" in floats) == (method == "vib")
    action = agent.act(obs_of(spec), np.zeros(2, np.float32) if base == "drq" else None)
    assert action.shape == (2,) and action.dtype == np.float32 and np.abs(action).max() <= 1


def test_stats_are_tensors_without_sync() -> None:
    spec = spec_for()
    stats = make_agent(tiny(), spec, seed=0).update(make_batch(spec))
    for name in ("critic_loss", "q1", "alpha", "mvd_shared", "recon_loss"):
        v = getattr(stats, name)
        assert isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad
    assert math.isnan(stats.vib_kl.item()) and "vib_kl" not in stats.to_floats()


def test_config_checks() -> None:
    with pytest.raises(ConfigError, match="exactly one camera"):
        make_agent(tiny(method="single"), spec_for("mvd"), seed=0)
    with pytest.raises(ConfigError, match=">= 2 cameras"):
        make_agent(tiny(method="mvd"), spec_for("single"), seed=0)
    with pytest.raises(ConfigError, match="no negative"):
        make_agent(
            tiny(method="mvd_shared_only", mvd=MVDConfig(shared_negatives=False)),
            spec_for(),
            seed=0,
        )


# -- gradient flow (backprop one loss alone) ------------------------------------------------------


def _reached(agent: Agent, loss: torch.Tensor) -> set[str]:
    """Parameter groups (encoders split into their modules) that `loss` gives a gradient."""
    groups: dict[str, list[nn.Parameter]] = {
        k: v for k, v in agent.parameter_groups().items() if k != "encoders"
    }
    for name, mod in agent.state.encoders.items():
        groups[f"encoders.{name}"] = list(mod.parameters())
    every = [p for ps in groups.values() for p in ps]
    for p in every:
        p.grad = None
    loss.backward(retain_graph=True)
    reached = {
        k
        for k, ps in groups.items()
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
    }
    for p in every:
        p.grad = None
    return reached


ENC = {"encoders.shared", "encoders.private"}


@pytest.mark.parametrize("variant", ["paper", "reference"])
def test_gradient_flow_mvd(variant: Variant) -> None:
    spec = spec_for()
    agent = make_agent(tiny(mvd=MVDConfig(variant=variant)), spec, seed=0)
    terms = agent.loss_terms(make_batch(spec))
    assert terms.aux is not None and terms.recon is not None
    assert _reached(agent, terms.aux.loss) == ENC  # MVD: both encoders, nothing else
    assert _reached(agent, terms.actor) == {"actor", "critic"}  # no encoder (detached z)
    assert _reached(agent, terms.critic) == ENC | {"critic"}
    assert _reached(agent, terms.recon.total) == ENC | {"decoder"}
    assert _reached(agent, terms.alpha) == {"log_alpha"}


def test_gradient_flow_bilinear_reaches_w() -> None:
    spec = spec_for()
    agent = make_agent(tiny(mvd=MVDConfig(similarity="bilinear")), spec, seed=0)
    terms = agent.loss_terms(make_batch(spec))
    assert terms.aux is not None
    assert _reached(agent, terms.aux.loss) == ENC | {"aux"}
    assert "aux" not in _reached(agent, terms.critic)


def test_gradient_flow_vib_and_drq() -> None:
    spec = spec_for("vib", proprio=2)
    agent = make_agent(tiny(method="vib", base="drq"), spec, seed=0)
    terms = agent.loss_terms(make_batch(spec))
    assert terms.aux is not None and terms.recon is None
    # the KL reaches only the third-person cameras' encoders (cameras 1 and 2)
    assert _reached(agent, terms.aux.loss) == {"encoders.view1", "encoders.view2"}
    assert _reached(agent, terms.critic) == {
        "encoders.view0",
        "encoders.view1",
        "encoders.view2",
        "critic",
    }
    assert _reached(agent, terms.actor) == {"actor", "critic"}


def test_targets_never_get_gradients() -> None:
    spec = spec_for()
    agent = make_agent(tiny(mvd=MVDConfig(variant="reference", key_tau=0.2)), spec, seed=0)
    for i in range(2):
        agent.update(make_batch(spec, seed=i))
    groups = agent.parameter_groups()
    for name in ("target_encoders", "critic_target", "key_encoders"):
        assert groups[name], name
        assert all(not p.requires_grad and p.grad is None for p in groups[name]), name


def test_update_encodes_each_camera_once() -> None:
    """Online encoders: o_t with grad + o_{t+1}; target encoders: o_{t+1}; each B*N images."""
    spec = spec_for()
    agent = make_agent(tiny(), spec, seed=0)
    calls: list[tuple[str, int]] = []
    for prefix, mods in (("online", agent.state.encoders), ("target", agent.state.target_encoders)):
        for name, mod in mods.items():
            mod.register_forward_hook(
                lambda m, args, out, key=f"{prefix}.{name}": calls.append((key, args[0].shape[0]))
            )
    agent.update(make_batch(spec))  # an actor step too (step 0)
    assert sorted(calls) == sorted(
        [
            ("online.shared", 3 * B),
            ("online.shared", 3 * B),
            ("online.private", 3 * B),
            ("online.private", 3 * B),
            ("target.shared", 3 * B),
            ("target.private", 3 * B),
        ]
    )


def test_drq_encodes_views_once_and_the_actor_sees_raw_obs() -> None:
    spec = spec_for(proprio=2)
    agent = make_agent(tiny(base="drq"), spec, seed=0)
    calls: list[tuple[str, torch.Tensor]] = []
    for prefix, mods in (("online", agent.state.encoders), ("target", agent.state.target_encoders)):
        for name, mod in mods.items():
            mod.register_forward_hook(
                lambda m, args, out, key=f"{prefix}.{name}": calls.append((key, args[0]))
            )
    batch = make_batch(spec)
    agent.update(batch)  # step 0: an actor step
    sizes = sorted((k, x.shape[0]) for k, x in calls)
    n = 3 * B  # one view of the batch, all cameras
    expected = [
        *[("online.shared", 2 * n), ("online.shared", 2 * n), ("online.shared", n)],  # o, o', raw
        *[("online.private", 2 * n), ("online.private", n), ("online.private", n)],  # o, o'0, o'1
        ("online.private", n),  # raw o for the actor
        *[("target.shared", 2 * n), ("target.private", 2 * n)],
    ]
    assert sizes == sorted(expected)
    raw = torch.stack([batch.obs[c] for c in spec.cameras], 1).reshape(n, *spec.image_shape)
    actor_inputs = [x for k, x in calls if k == "online.shared" and x.shape[0] == n]
    assert len(actor_inputs) == 1 and torch.equal(actor_inputs[0], raw)


@needs_bf16
def test_bf16_update_close_to_fp32() -> None:
    spec = spec_for()
    batch = make_batch(spec)
    s32 = make_agent(tiny(), spec, seed=0).update(batch).to_floats()
    s16 = make_agent(tiny(precision="bfloat16", channels_last=True), spec, seed=0).update(batch)
    for k, v in s16.to_floats().items():
        assert v == pytest.approx(s32[k], rel=0.1, abs=0.02), k


def test_polyak_rates() -> None:
    spec = spec_for()
    agent = make_agent(tiny(target_update_every=1, critic_tau=0.25, encoder_tau=0.5), spec, seed=0)
    before_t = [p.clone() for p in agent.state.critic_target.parameters()]
    before_e = [p.clone() for p in agent.state.target_encoders.parameters()]
    agent.update(make_batch(spec))
    for t0, t1, p in zip(
        before_t,
        agent.state.critic_target.parameters(),
        agent.state.critic.parameters(),
        strict=True,
    ):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * p)
    for t0, t1, p in zip(
        before_e,
        agent.state.target_encoders.parameters(),
        agent.state.encoders.parameters(),
        strict=True,
    ):
        torch.testing.assert_close(t1, 0.5 * t0 + 0.5 * p)


# -- cameras --------------------------------------------------------------------------------------


def test_draw_cameras_uniform_within_subset_and_reproducible() -> None:
    pick = draw_cameras(4000, [0, 2], torch.Generator().manual_seed(0))
    for idx in (pick.shared_B, pick.private_B):
        counts = torch.bincount(idx, minlength=3)
        assert counts[1] == 0 and abs(counts[0].item() - 2000) < 200
    assert (pick.shared_B != pick.private_B).any()  # independent
    again = draw_cameras(4000, [0, 2], torch.Generator().manual_seed(0))
    assert torch.equal(pick.shared_B, again.shared_B) and torch.equal(
        pick.private_B, again.private_B
    )
    one = draw_cameras(5, [1], torch.Generator())
    assert one.shared_B.tolist() == one.private_B.tolist() == [1] * 5


def _sp(policy: Policy, obs: dict[str, np.ndarray], cam: str) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(obs[cam]).unsqueeze(0)
    with torch.no_grad():
        return policy.encoders["shared"](x)[0], policy.encoders["private"](x)[0]


def test_one_camera_gives_its_own_shared_and_private() -> None:
    spec = spec_for()
    policy = Policy(tiny(), spec, seed=0)
    obs = obs_of(spec)
    for cam in spec.cameras:
        s, p = _sp(policy, obs, cam)
        torch.testing.assert_close(policy.representation(obs, cameras=[cam]), torch.cat([s, p]))
        only = {cam: obs[cam]}  # an obs holding just that camera works the same
        torch.testing.assert_close(policy.representation(only), torch.cat([s, p]))


def test_subset_uses_only_its_cameras() -> None:
    spec = spec_for()
    policy = Policy(tiny(), spec, seed=0)
    obs = obs_of(spec)
    subset = ["first_person", "third_person_side"]
    combos = {
        (i, j): torch.cat([_sp(policy, obs, i)[0], _sp(policy, obs, j)[1]])
        for i in subset
        for j in subset
    }
    seen = set()
    for _ in range(40):
        z = policy.representation(obs, cameras=subset)
        match = [k for k, v in combos.items() if torch.equal(v, z)]
        assert len(match) == 1
        seen.add(match[0])
    assert seen == set(combos)  # every (i, j) of the subset, independently drawn


def test_act_generator_makes_cameras_reproducible() -> None:
    spec = spec_for()
    obs = obs_of(spec)
    a, b = Policy(tiny(), spec, seed=3), Policy(tiny(), spec, seed=3)
    za = [a.representation(obs) for _ in range(10)]
    zb = [b.representation(obs) for _ in range(10)]
    assert all(torch.equal(x, y) for x, y in zip(za, zb, strict=True))
    assert len({tuple(z.tolist()) for z in za}) > 1  # the draw changes from call to call


def test_vib_missing_camera_contributes_zeros() -> None:
    spec = spec_for("vib")
    policy = Policy(tiny(method="vib"), spec, seed=0)
    obs = obs_of(spec)
    z1 = policy.representation(obs, cameras=["first_person"])
    obs2 = dict(obs, third_person_side=np.zeros_like(obs["third_person_side"]))
    z2 = policy.representation(obs2, cameras=["first_person"])
    assert torch.equal(z1, z2)
    assert not torch.equal(z1, policy.representation(obs))


def test_act_rejects_unknown_or_missing_cameras() -> None:
    spec = spec_for()
    policy = Policy(tiny(), spec, seed=0)
    with pytest.raises(ValueError, match="unknown camera"):
        policy.act(obs_of(spec), cameras=["nope"])
    with pytest.raises(ValueError, match="not in obs"):
        policy.act({"first_person": obs_of(spec)["first_person"]}, cameras=["third_person_side"])


def test_policy_tensors_round_trip_to_policy() -> None:
    spec = spec_for(proprio=2)
    cfg = tiny(base="drq")
    agent = make_agent(cfg, spec, seed=0)
    for i in range(2):
        agent.update(make_batch(spec, seed=i))
    tensors = agent.policy_tensors()
    assert all(k.startswith(("encoders.", "actor.")) for k in tensors)
    assert all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors.values())
    policy = Policy(cfg, spec, seed=1)
    arrays = {k: v.numpy() for k, v in tensors.items()}
    for a in arrays.values():
        a.setflags(write=False)  # as decoded from the wire
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.load_tensors(arrays)
    obs, proprio = obs_of(spec, 4), np.array([0.1, -0.2], np.float32)
    for cam in spec.cameras:  # one camera: no random draw, deterministic: no noise
        a = agent.act(obs, proprio, cameras=[cam], deterministic=True)
        b = policy.act(obs, proprio, cameras=[cam], deterministic=True)
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="mismatch"):
        policy.load_tensors({k: v for k, v in tensors.items() if not k.startswith("actor.")})


def test_same_seed_same_initial_policy() -> None:
    spec = spec_for()
    agent, policy = make_agent(tiny(), spec, seed=7), Policy(tiny(), spec, seed=7)
    for k, v in agent.policy_tensors().items():
        assert torch.equal(v, policy.tensors()[k]), k


# -- determinism and exact resume -----------------------------------------------------------------


def test_construction_leaves_global_rng_alone() -> None:
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    make_agent(tiny(), spec_for(), seed=0)
    Policy(tiny(), spec_for(), seed=0)
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("base", ["sac_ae", "drq"])
def test_same_seed_same_parameters_whatever_the_global_rng(base: str) -> None:
    """Determinism (the stored-number golden test is tests/test_golden.py)."""
    spec = spec_for(proprio=2 if base == "drq" else 0)

    def run() -> str:
        torch.manual_seed(123)  # the global RNG must not matter
        agent = make_agent(tiny(base=base), spec, seed=11)
        for i in range(5):
            agent.update(make_batch(spec, seed=i))
        return checksum(agent)

    first = run()
    torch.manual_seed(999)
    assert run() == first
    other = make_agent(tiny(base=base), spec, seed=12)
    for i in range(5):
        other.update(make_batch(spec, seed=i))
    assert checksum(other) != first


@pytest.mark.parametrize(
    ("base", "mvd", "fast"),
    [
        ("sac_ae", MVDConfig(), False),
        ("sac_ae", MVDConfig(), True),
        ("drq", MVDConfig(variant="reference", key_tau=0.1, similarity="bilinear"), False),
    ],
)
def test_state_dict_resume_is_exact(base: str, mvd: MVDConfig, fast: bool) -> None:
    """fast: the production path (precision 'auto': bf16 autocast where the CPU computes it,
    channels_last, fused conv+ReLU kernels)."""
    spec = spec_for(proprio=2 if base == "drq" else 0)
    cfg = tiny(base=base, mvd=mvd)
    if fast:
        cfg = replace(cfg, precision="auto", channels_last=True)
    a = make_agent(cfg, spec, seed=0)
    for i in range(3):
        a.update(make_batch(spec, seed=i))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = make_agent(cfg, spec, seed=42)  # different init: everything must come from the state
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.step == 3 and checksum(a) == checksum(b)
    sa = a.update(make_batch(spec, seed=3))
    sb = b.update(make_batch(spec, seed=3))
    assert checksum(a) == checksum(b)
    for (k, va), vb in zip(sa.to_floats().items(), sb.to_floats().values(), strict=True):
        assert va == vb, k
    obs = obs_of(spec)
    proprio = np.zeros(2, np.float32) if base == "drq" else None
    np.testing.assert_array_equal(a.act(obs, proprio), b.act(obs, proprio))


@pytest.mark.parametrize(
    ("base", "mvd"),
    [("sac_ae", MVDConfig()), ("drq", MVDConfig(variant="reference", key_tau=0.1))],
)
def test_slim_state_keeps_the_online_networks_and_rebuilds_the_rest(
    base: str, mvd: MVDConfig
) -> None:
    """A study's carry (slim_state): the online modules, log α, step and generators exactly;
    the EMA modules become the online ones, the optimisers' moments start from zero."""
    spec = spec_for(proprio=2 if base == "drq" else 0)
    cfg = tiny(base=base, mvd=mvd)
    a = make_agent(cfg, spec, seed=0)
    for i in range(3):
        a.update(make_batch(spec, seed=i))
    full, slim = io.BytesIO(), io.BytesIO()
    torch.save(a.state_dict(), full)
    torch.save(slim_state(a.state_dict()), slim)
    assert len(slim.getvalue()) < 0.5 * len(full.getvalue())
    slim.seek(0)
    b = make_agent(cfg, spec, seed=42)
    b.load_state_dict(torch.load(slim, weights_only=True))
    mods_a, mods_b = a.state.modules(), b.state.modules()
    for name, mod in mods_b.items():
        want = mods_a[TARGETS.get(name, name)].state_dict()  # a target: its online module
        for k, v in mod.state_dict().items():
            assert torch.equal(v, want[k]), (name, k)
    assert any(  # the EMA copies really did lag: the slim load moved them
        not torch.equal(v, mods_a[name].state_dict()[k])
        for name in TARGETS
        if name in mods_a
        for k, v in mods_a[TARGETS[name]].state_dict().items()
    )
    assert b.step == 3 and torch.equal(b.state.log_alpha, a.state.log_alpha)
    assert all(not o.state for o in b.state.optimizers.values())
    obs = obs_of(spec)
    proprio = np.zeros(2, np.float32) if base == "drq" else None
    np.testing.assert_array_equal(a.act(obs, proprio), b.act(obs, proprio))
    stats = b.update(make_batch(spec, seed=3)).to_floats()  # and it trains on
    assert all(math.isfinite(v) for v in stats.values())
    assert any(o.state for o in b.state.optimizers.values())


# -- a tiny end-to-end learning problem -----------------------------------------------------------


def _bandit(rng: np.random.Generator, n: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Context c = ±1 shown as a bright square on the left/right (cam_a) or top/bottom (cam_b)."""
    c = rng.choice([-1.0, 1.0], size=n)
    a = rng.integers(0, 40, (n, 3, 16, 16)).astype(np.uint8)
    b = a.copy()
    for k in range(n):
        if c[k] > 0:
            a[k, :, 4:12, 1:7] = 255
            b[k, 1, 1:7, 4:12] = 255
        else:
            a[k, :, 4:12, 9:15] = 255
            b[k, 1, 9:15, 4:12] = 255
    return {"cam_a": a, "cam_b": b}, c


def _reward(action: np.ndarray, c: np.ndarray) -> np.ndarray:
    return 1.0 - (action[:, 0] - 0.6 * c) ** 2


def test_learns_a_contextual_bandit() -> None:
    spec = ObsSpec(("cam_a", "cam_b"), (3, 16, 16), 1, 0)
    cfg = tiny(batch_size=32, hidden_dim=64, actor_update_every=1, target_update_every=1)
    agent = make_agent(cfg, spec, seed=0)
    rng = np.random.default_rng(0)

    def evaluate() -> float:
        obs, c = _bandit(np.random.default_rng(123), 40)
        acts = np.stack(
            [agent.act({k: v[i] for k, v in obs.items()}, deterministic=True) for i in range(40)]
        )
        return float(_reward(acts, c).mean())

    # Replay of one-step episodes (not_done = 0): random actions first, then the policy's.
    obs_all, c_all = _bandit(rng, 600)
    acts_all = rng.uniform(-1, 1, (600, 1)).astype(np.float32)
    before = evaluate()
    losses = []
    for it in range(250):
        idx = rng.integers(0, 600, 32)
        images = {k: torch.from_numpy(v[idx]) for k, v in obs_all.items()}
        batch = Batch(
            obs=images,
            next_obs=images,
            action=torch.from_numpy(acts_all[idx]),
            reward=torch.from_numpy(_reward(acts_all[idx], c_all[idx]).astype(np.float32)).view(
                -1, 1
            ),
            not_done=torch.zeros(32, 1),
        )
        losses.append(agent.update(batch).critic_loss)
        if it % 50 == 49:  # refresh part of the replay with on-policy actions
            for k in rng.integers(0, 600, 64):
                acts_all[k] = agent.act({n: v[k] for n, v in obs_all.items()})
    after = evaluate()
    first, last = torch.stack(losses[:20]).mean().item(), torch.stack(losses[-20:]).mean().item()
    assert last < 0.5 * first, (first, last)
    assert after > before + 0.1 and after > 0.8, (before, after)


@pytest.mark.timeout(180)
def test_learns_the_smoke_task() -> None:
    """SAC-AE + MVD on mvd.envs' smoke task (with its proprio, as MetaWorld runs): a small loop
    with a replay of its own; the critic loss falls and the deterministic return improves."""
    from mvd.envs import make, obs_spec

    env = make("smoke", image_size=16, seed=0, proprio=True)
    spec = obs_spec(env)
    cfg = tiny(batch_size=32, hidden_dim=64, actor_update_every=1, target_update_every=1)
    agent = make_agent(cfg, spec, seed=0)
    rng = np.random.default_rng(0)
    steps, warmup, P = 600, 100, spec.proprio_dim
    obs_buf = {c: np.zeros((steps, *spec.image_shape), np.uint8) for c in spec.cameras}
    next_buf = {c: np.zeros((steps, *spec.image_shape), np.uint8) for c in spec.cameras}
    pro_buf, next_pro_buf = np.zeros((steps, P), np.float32), np.zeros((steps, P), np.float32)
    act_buf = np.zeros((steps, spec.action_dim), np.float32)
    rew_buf, nd_buf = np.zeros((steps, 1), np.float32), np.ones((steps, 1), np.float32)

    def evaluate() -> float:
        ev = make("smoke", image_size=16, seed=1, proprio=True)
        total = 0.0
        for ep in range(8):
            o, _ = ev.reset(seed=100 + ep)
            done = False
            while not done:
                a = agent.act(o, o["proprio"], deterministic=True)
                o, r, term, trunc, _ = ev.step(a)
                total += float(r)
                done = term or trunc
        return total / 8

    def sample(n: int) -> Batch:
        idx = rng.integers(0, n, 32)
        return Batch(
            obs={c: torch.from_numpy(v[idx]) for c, v in obs_buf.items()},
            next_obs={c: torch.from_numpy(v[idx]) for c, v in next_buf.items()},
            action=torch.from_numpy(act_buf[idx]),
            reward=torch.from_numpy(rew_buf[idx]),
            not_done=torch.from_numpy(nd_buf[idx]),
            proprio=torch.from_numpy(pro_buf[idx]),
            next_proprio=torch.from_numpy(next_pro_buf[idx]),
        )

    before = evaluate()
    o, _ = env.reset(seed=0)
    losses, returns = [], []
    for t in range(steps):
        if t < warmup:
            a = rng.uniform(-1, 1, spec.action_dim).astype(np.float32)
        else:
            a = agent.act(o, o["proprio"])
        o2, r, term, trunc, _ = env.step(a)
        for c in spec.cameras:
            obs_buf[c][t], next_buf[c][t] = o[c], o2[c]
        pro_buf[t], next_pro_buf[t] = o["proprio"], o2["proprio"]
        act_buf[t], rew_buf[t], nd_buf[t] = a, r, 0.0 if term else 1.0
        o = env.reset()[0] if term or trunc else o2
        if t >= warmup:
            losses.append(agent.update(sample(t + 1)).critic_loss)
        if t in (399, 599):
            returns.append(evaluate())
    first, last = torch.stack(losses[:100]).mean().item(), torch.stack(losses[-100:]).mean().item()
    assert last < 0.8 * first, (first, last)
    # Over agent seeds 0-3 (800-step runs): return -13..-19 at init, -6..-8 at 600 steps, the
    # critic loss 0.5-0.6 -> 0.14-0.2 (optimum return ~ -2).
    assert max(returns) > before + 4.0, (before, returns)


def test_random_shift_same_for_every_camera() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (5, 1, 3, 16, 16), dtype=torch.uint8, generator=g)
    obs = torch.cat([x, x], dim=1)  # two identical cameras
    out = random_shift(obs, 4, torch.Generator().manual_seed(1))
    assert out.shape == obs.shape and out.dtype == torch.uint8
    assert torch.equal(out[:, 0], out[:, 1])
    assert not torch.equal(out, obs)
    assert torch.equal(random_shift(obs, 0, g), obs)
    # A shift is a translation with replicated borders: the centre stays inside the image.
    img = torch.zeros(1, 1, 1, 16, 16, dtype=torch.uint8)
    img[..., 8, 8] = 255
    moved = random_shift(img, 4, torch.Generator().manual_seed(2))
    ys, xs = torch.nonzero(moved[0, 0, 0], as_tuple=True)
    assert len(ys) == 1 and abs(ys.item() - 8) <= 4 and abs(xs.item() - 8) <= 4
    # Equal to ReplicationPad2d + a crop at the generator's offsets.
    gen = torch.Generator().manual_seed(3)
    out = random_shift(obs, 2, gen)
    offsets = torch.randint(0, 5, (5, 2), generator=torch.Generator().manual_seed(3))
    padded = nn.ReplicationPad2d(2)(obs.view(5, 6, 16, 16).float())
    for b, (dy, dx) in enumerate(offsets.tolist()):
        expected = padded[b, :, dy : dy + 16, dx : dx + 16].to(torch.uint8).view(2, 3, 16, 16)
        assert torch.equal(out[b], expected)
