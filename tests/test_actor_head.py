"""The single-camera actor's own encoder head (the official baseline and SAC-AE's actor: convs
tied to the critic's and detached, its own Linear + LayerNorm + tanh trained by L_π), and the
width of z = s (`agent.shared_only_dim`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from agent_helpers import CAMS3, TINY, make_batch, net

from mvd.agents import Policy, make_agent
from mvd.config import AgentConfig, ConfigError
from mvd.nets import Encoder, FeatureHead
from mvd.types import ObsSpec

SINGLE = ObsSpec(CAMS3[:1], (3, 16, 16), 2, 0)
MULTI = ObsSpec(CAMS3, (3, 16, 16), 2, 0)


def cfg(**kw: object) -> AgentConfig:
    return replace(TINY, **kw)  # type: ignore[arg-type]


def test_auto_gives_single_its_own_head_and_every_other_method_none() -> None:
    assert "actor_head" in make_agent(cfg(method="single"), SINGLE, seed=0).state.encoders
    for method in ("mvd", "mvd_shared_only", "randomised", "vib"):
        assert "actor_head" not in make_agent(cfg(method=method), MULTI, seed=0).state.encoders
    assert (
        "actor_head"
        not in make_agent(cfg(method="single", actor_head="shared"), SINGLE, seed=0).state.encoders
    )
    assert (
        "actor_head"
        in make_agent(cfg(method="mvd_shared_only", actor_head="own"), MULTI, seed=0).state.encoders
    )
    with pytest.raises(ConfigError, match=r"agent\.actor_head"):
        AgentConfig(method="mvd", actor_head="own")


def test_only_the_actor_adam_steps_the_head_and_only_l_pi_reaches_it() -> None:
    agent = make_agent(cfg(method="single"), SINGLE, seed=0)
    head = {id(p) for p in net(agent.state.encoders, "actor_head", FeatureHead).parameters()}
    for name, opt in agent.state.optimizers.items():
        owned = {id(p) for g in opt.param_groups for p in g["params"]}
        assert (head <= owned) == (name == "actor"), name
        assert not (head & owned) or name == "actor", name
    terms = agent.loss_terms(make_batch(SINGLE))
    params = list(net(agent.state.encoders, "actor_head", FeatureHead).parameters())
    conv = list(net(agent.state.encoders, "shared", Encoder).convs.parameters())
    g_actor = torch.autograd.grad(terms.actor, params + conv, retain_graph=True, allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in g_actor[: len(params)])
    assert all(g is None for g in g_actor[len(params) :])  # the convs are detached for the actor
    g_critic = torch.autograd.grad(terms.critic, params, retain_graph=True, allow_unused=True)
    assert all(g is None for g in g_critic)


def test_an_update_moves_the_head_on_actor_steps_only() -> None:
    agent = make_agent(cfg(method="single"), SINGLE, seed=0)
    w = net(agent.state.encoders, "actor_head", FeatureHead).linear.weight
    before = w.detach().clone()
    agent.update(make_batch(SINGLE, seed=1))  # step 0: an actor step (actor_update_every 2)
    after_actor = w.detach().clone()
    assert not torch.equal(after_actor, before)
    agent.update(make_batch(SINGLE, seed=2))  # step 1: no actor step
    assert torch.equal(w.detach(), after_actor)


def test_the_policy_acts_on_the_head_and_the_broadcast_carries_it() -> None:
    agent = make_agent(cfg(method="single"), SINGLE, seed=0)
    agent.update(make_batch(SINGLE))
    tensors = agent.policy_tensors()
    assert any(k.startswith("encoders.actor_head.") for k in tensors)
    policy = Policy(cfg(method="single"), SINGLE, seed=5)
    policy.load_tensors(tensors)
    obs = {"first_person": np.random.default_rng(0).integers(0, 256, (3, 16, 16), np.uint8)}
    z = policy.representation(obs)
    x = torch.as_tensor(obs["first_person"]).unsqueeze(0)
    enc = policy.encoders["shared"]
    head = policy.encoders["actor_head"]
    assert isinstance(enc, Encoder) and isinstance(head, FeatureHead)
    with torch.no_grad():
        torch.testing.assert_close(z, head(enc.conv_features(x))[0])
        assert not torch.allclose(z, enc(x)[0])  # not the critic's z
    np.testing.assert_array_equal(
        policy.act(obs, deterministic=True), agent.act(obs, deterministic=True)
    )


def test_shared_only_dim_sets_the_width_of_z() -> None:
    default = make_agent(cfg(method="mvd_shared_only"), MULTI, seed=0)
    assert default.rep.z_dim == 2 * TINY.feature_dim
    narrow = make_agent(cfg(method="mvd_shared_only", shared_only_dim=5), MULTI, seed=0)
    assert narrow.rep.z_dim == 5
    narrow.update(make_batch(MULTI))  # the MVD loss, decoder and heads follow the width
    single = make_agent(cfg(method="single", shared_only_dim=6), SINGLE, seed=0)
    assert net(single.state.encoders, "actor_head", FeatureHead).linear.out_features == 6
    with pytest.raises(ConfigError, match=r"agent\.shared_only_dim"):
        AgentConfig(shared_only_dim=-1)
