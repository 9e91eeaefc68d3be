"""VIB as Hsu et al. 2022 built it (`moojink/drqv2` `meta_drqv2.py`): one test per property."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
from agent_helpers import CAMS3, TINY, make_batch, net

from mvd.agents import Policy, make_agent
from mvd.agents.representation import VIBConcat
from mvd.config import AgentConfig
from mvd.nets import Encoder, FeatureHead
from mvd.types import ObsSpec

SPEC = ObsSpec(CAMS3, (3, 16, 16), 2, 0)
D = TINY.feature_dim


def vib(**kw: object) -> AgentConfig:
    return replace(TINY, method="vib", **kw)  # type: ignore[arg-type]


def obs_of(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, SPEC.image_shape, dtype=np.uint8) for c in SPEC.cameras}


def images(seed: int = 0, b: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, len(CAMS3), *SPEC.image_shape), dtype=torch.uint8, generator=g)


def test_one_encoder_per_camera_and_z_is_their_concatenation() -> None:
    rep = VIBConcat(vib(), SPEC)
    nets = rep.build()
    encs = [nets[f"view{n}"] for n in range(3)]
    assert len({id(p) for e in encs for p in e.parameters()}) == sum(
        len(list(e.parameters())) for e in encs
    )  # no parameter shared between cameras
    x = images()
    feats = rep.encode(nets, x)  # no noise: the means
    z = rep.compose(nets, feats, rep.draw(4, torch.Generator(), x.device))
    assert z.shape == (4, 3 * D) and rep.z_dim == 3 * D
    # Plain concatenation in camera order: slot 0 is the first-person encoder's output as is,
    # slots 1 and 2 the third-person means.
    assert torch.equal(z[:, :D], encs[0](x[:, 0]))
    assert torch.equal(z[:, D : 2 * D], encs[1](x[:, 1])[:, :D])
    # A change in one camera's image moves only that camera's slot.
    y = x.clone()
    y[:, 2] = 255 - y[:, 2]
    z2 = rep.compose(nets, rep.encode(nets, y), rep.draw(4, torch.Generator(), x.device))
    assert torch.equal(z2[:, : 2 * D], z[:, : 2 * D]) and not torch.equal(
        z2[:, 2 * D :], z[:, 2 * D :]
    )


def test_bottleneck_mean_and_log_std_pass_layernorm_and_tanh() -> None:
    rep = VIBConcat(vib(), SPEC)
    nets = rep.build()
    with torch.no_grad():
        for p in net(nets, "view1", Encoder).head.parameters():
            p.mul_(1e4)  # a head that would give huge raw outputs
    feats = rep.encode(nets, images())
    assert feats.mu_BKD is not None and feats.log_std_BKD is not None
    assert feats.mu_BKD.shape == feats.log_std_BKD.shape == (4, 2, D)  # cameras 1 and 2
    assert feats.log_std_BKD.abs().max() <= 1.0 and feats.mu_BKD.abs().max() <= 1.0
    assert feats.log_std_BKD.exp().min() >= math.exp(-1) - 1e-6  # σ never below 1/e
    # LayerNorm: over the 2D outputs of a camera, before tanh, mean 0 and unit variance.
    raw = torch.atanh(
        torch.cat([feats.mu_BKD[:, 0], feats.log_std_BKD[:, 0]], -1).clamp(-0.999, 0.999)
    )
    assert raw.mean(-1).abs().max() < 0.2


def test_bottleneck_is_sampled_with_noise_and_the_mean_without() -> None:
    rep = VIBConcat(vib(), SPEC)
    nets = rep.build()
    x = images()
    mean = rep.encode(nets, x)
    s1 = rep.encode(nets, x, noise=torch.Generator().manual_seed(1))
    s2 = rep.encode(nets, x, noise=torch.Generator().manual_seed(2))
    assert mean.shared_BND is not None and s1.shared_BND is not None and s2.shared_BND is not None
    assert torch.equal(s1.shared_BND[:, 0], mean.shared_BND[:, 0])  # first person: no bottleneck
    assert not torch.equal(s1.shared_BND[:, 1:], s2.shared_BND[:, 1:])
    assert mean.mu_BKD is not None and mean.log_std_BKD is not None
    # u = mu + σ·ε with ε ~ N(0, 1): the standardised noise has unit scale.
    eps = (s1.shared_BND[:, 1:] - mean.mu_BKD) / mean.log_std_BKD.exp()
    assert 0.5 < float(eps.detach().std()) < 1.5


def test_update_samples_in_every_pass_targets_included() -> None:
    agent = make_agent(vib(), SPEC, seed=0)
    batch = make_batch(SPEC)
    obs_V = torch.stack([batch.obs[c] for c in CAMS3], dim=1)
    next_V = torch.stack([batch.next_obs[c] for c in CAMS3], dim=1)
    x = agent._inputs(batch)  # SAC-AE: the views are o_t and o_{t+1} themselves
    enc = agent._encode(x, with_aux=True, with_actor_obs=True)
    mean_next = agent.rep.encode(agent.state.target_encoders, next_V)
    assert enc.next_target.shared_BND is not None and mean_next.shared_BND is not None
    assert torch.equal(enc.next_target.shared_BND[:, 0], mean_next.shared_BND[:, 0])
    assert not torch.allclose(enc.next_target.shared_BND[:, 1:], mean_next.shared_BND[:, 1:])
    mean_obs = agent.rep.encode(agent.state.encoders, obs_V)
    assert enc.obs.shared_BND is not None and mean_obs.shared_BND is not None
    assert not torch.allclose(enc.obs.shared_BND[:, 1:], mean_obs.shared_BND[:, 1:])


def test_evaluation_acts_on_the_mean_and_exploration_samples() -> None:
    policy = Policy(vib(), SPEC, seed=0)
    obs = obs_of()
    det = [policy.representation(obs, deterministic=True) for _ in range(3)]
    assert all(torch.equal(det[0], z) for z in det)
    explore = [policy.representation(obs) for _ in range(3)]
    assert not torch.equal(explore[0], explore[1])
    assert torch.equal(explore[0][:D], det[0][:D])  # the first-person slot has no noise
    a1 = policy.act(obs, deterministic=True)
    a2 = policy.act(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)


def test_decoder_reads_pre_bottleneck_features() -> None:
    agent = make_agent(vib(), SPEC, seed=0)  # SAC-AE: a decoder
    terms = agent.loss_terms(make_batch(SPEC))
    assert terms.recon is not None
    nets = agent.state.encoders
    for p in agent.parameter_groups()["encoders"]:
        p.grad = None
    terms.recon.total.backward(retain_graph=True)
    # The third-person reconstruction reaches the convs through its own head, never the
    # bottleneck's (mu, log_std) head.
    for n in (1, 2):
        view = net(nets, f"view{n}", Encoder)
        assert view.head.weight.grad is None
        first_conv = view.convs[0]
        assert isinstance(first_conv, torch.nn.Conv2d) and first_conv.weight.grad is not None
        assert net(nets, f"recon{n}", FeatureHead).linear.weight.grad is not None
    assert (
        net(nets, "view0", Encoder).head.weight.grad is not None
    )  # first person: its z slot is pre-bottleneck


def test_drq_builds_no_decoder_heads_and_beta_defaults_to_hsu() -> None:
    nets = VIBConcat(vib(base="drq"), SPEC).build()
    assert set(nets) == {"view0", "view1", "view2"}
    assert AgentConfig().vib_beta == 1.0  # Hsu et al.'s vib_kl_weight
    agent = make_agent(vib(base="drq"), SPEC, seed=0)
    terms = agent.loss_terms(make_batch(SPEC))
    assert terms.aux is not None and terms.aux.vib_kl is not None
    assert float(terms.aux.loss.detach()) == float(terms.aux.vib_kl.detach())  # β = 1: the KL


def test_missing_cameras_contribute_zeros() -> None:
    policy = Policy(vib(), SPEC, seed=0)
    z = policy.representation(obs_of(), cameras=["third_person_front"], deterministic=True)
    assert torch.equal(z[:D], torch.zeros(D)) and torch.equal(z[2 * D :], torch.zeros(D))
    assert z[D : 2 * D].abs().sum() > 0
