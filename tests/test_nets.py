"""Shapes, initialisation and distributions of mvd.nets (and its kernels, mvd.kernels)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from agent_helpers import CAMS3, TINY, make_batch, needs_bf16
from torch import nn
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from mvd import kernels
from mvd.agents import Agent, make_agent
from mvd.agents.aux import AuxInputs, MVDAux
from mvd.agents.representation import Features
from mvd.config import ConfigError, MVDConfig, Variant
from mvd.kernels import conv_relu, resolve_precision
from mvd.losses import mvd_loss_paper
from mvd.nets import (
    Actor,
    Bilinear,
    Critic,
    Decoder,
    Encoder,
    init_weights,
    squash_log_std,
    tanh_gaussian,
)
from mvd.types import ObsSpec


def _images(n: int, shape: tuple[int, int, int], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize(
    ("shape", "layers", "conv_hw"),
    [
        ((3, 84, 84), 4, (35, 35)),
        ((9, 84, 84), 4, (35, 35)),
        ((3, 16, 16), 2, (5, 5)),
        ((3, 17, 20), 2, (6, 7)),
    ],
)
def test_encoder_shapes_from_dummy_pass(shape, layers, conv_hw) -> None:
    enc = Encoder(shape, 7, num_filters=8, num_layers=layers)
    assert enc.conv_shape == (8, *conv_hw)
    assert enc.head.in_features == 8 * conv_hw[0] * conv_hw[1]
    out = enc(_images(4, shape))
    assert out.shape == (4, 7)
    assert out.abs().max() < 1.0  # tanh


def test_encoder_rejects_wrong_shape() -> None:
    enc = Encoder((3, 16, 16), 4, num_filters=4, num_layers=2)
    with pytest.raises(AssertionError, match="Encoder expects"):
        enc(_images(2, (3, 16, 17)))


@pytest.mark.parametrize(
    ("shape", "layers"),
    [((3, 84, 84), 4), ((9, 84, 84), 4), ((3, 16, 16), 2), ((3, 17, 20), 2), ((6, 15, 15), 3)],
)
def test_decoder_reconstructs_the_exact_image_size(shape, layers) -> None:
    enc = Encoder(shape, 6, num_filters=4, num_layers=layers)
    dec = Decoder(10, enc)
    assert dec(torch.randn(3, 10)).shape == (3, *shape)


def test_encoder_weights_shared_across_cameras_in_one_call() -> None:
    enc = Encoder((3, 16, 16), 5, num_filters=4, num_layers=2)
    x_BN = _images(6, (3, 16, 16)).view(2, 3, 3, 16, 16)
    together = enc(x_BN.reshape(6, 3, 16, 16)).view(2, 3, 5)
    for n in range(3):
        torch.testing.assert_close(together[:, n], enc(x_BN[:, n]))


def test_channels_last_and_bf16_agree_with_fp32() -> None:
    torch.manual_seed(0)
    enc = Encoder((3, 16, 16), 5, num_filters=8, num_layers=2)
    init_weights(enc, torch.Generator().manual_seed(0))
    enc_cl = Encoder((3, 16, 16), 5, num_filters=8, num_layers=2, channels_last=True)
    enc_cl.load_state_dict(enc.state_dict())
    x = _images(4, (3, 16, 16))
    torch.testing.assert_close(enc_cl(x), enc(x), atol=1e-5, rtol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc_cl(x)
    assert out.dtype == torch.float32  # LayerNorm + tanh leave autocast in fp32
    torch.testing.assert_close(out, enc(x), atol=0.05, rtol=0.05)


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, pytest.param(torch.bfloat16, marks=needs_bf16)])
def test_fused_conv_relu_matches_the_unfused_pair(transposed: bool, dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    conv = (nn.ConvTranspose2d if transposed else nn.Conv2d)(4, 6, 3, stride=1 if transposed else 2)
    conv = conv.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    x0 = torch.randn(3, 4, 9, 9).to(dtype).contiguous(memory_format=torch.channels_last)

    def run(fused: bool) -> list[torch.Tensor]:
        conv.zero_grad()
        x = x0.clone().requires_grad_(True)
        if fused:
            y = conv_relu(conv, x)
        else:
            y = torch.relu(
                (F.conv_transpose2d if transposed else F.conv2d)(
                    x, conv.weight.to(dtype), conv.bias.to(dtype), stride=conv.stride
                )
            )
        (y.float() * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        assert x.grad is not None and conv.weight.grad is not None and conv.bias.grad is not None
        return [y, x.grad, conv.weight.grad, conv.bias.grad]

    fused, plain = run(True), run(False)
    assert fused[0].is_contiguous(memory_format=torch.channels_last)
    for a, b in zip(fused, plain, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("bf16", "fast"), [(False, False), (True, False), (True, True)])
def test_precision_resolves_to_what_the_hardware_computes(
    monkeypatch: pytest.MonkeyPatch, bf16: bool, fast: bool
) -> None:
    """'auto' takes bf16 only where it is fast; an explicit 'bfloat16' the CPU cannot compute
    is a ConfigError naming the field and the allowed values (not a crash at the first update)."""
    monkeypatch.setattr(kernels, "_CPU_BF16", bf16)
    monkeypatch.setattr(kernels, "_CPU_BF16_FAST", fast)
    assert resolve_precision("float32", "cpu") == "float32"
    assert resolve_precision("auto", "cpu") == ("bfloat16" if fast else "float32")
    if bf16:
        assert resolve_precision("bfloat16", "cpu") == "bfloat16"
    else:
        with pytest.raises(
            ConfigError, match=r"agent\.precision='bfloat16'.*allowed: 'float32' or 'auto'"
        ):
            resolve_precision("bfloat16", "cpu")
        with pytest.raises(ConfigError, match=r"agent\.precision"):
            make_agent(
                replace(TINY, precision="bfloat16"),
                ObsSpec(CAMS3, (3, 16, 16), 2),
                seed=0,
            )
    agent = make_agent(replace(TINY, precision="auto"), ObsSpec(CAMS3, (3, 16, 16), 2), seed=0)
    assert agent.precision == ("bfloat16" if fast else "float32")


def test_decoder_channels_last_bf16_agrees_with_fp32() -> None:
    enc = Encoder((3, 16, 16), 5, num_filters=8, num_layers=3)
    dec = Decoder(6, enc)
    init_weights(dec, torch.Generator().manual_seed(0))
    dec_cl = Decoder(6, enc, channels_last=True)
    dec_cl.load_state_dict(dec.state_dict())
    z = torch.randn(4, 6)
    torch.testing.assert_close(dec_cl(z), dec(z), atol=1e-5, rtol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = dec_cl(z)
    torch.testing.assert_close(out.float(), dec(z), atol=0.05, rtol=0.05)


def test_init_is_delta_orthogonal_and_orthogonal() -> None:
    enc = Encoder((3, 16, 16), 6, num_filters=8, num_layers=2)
    init_weights(enc, torch.Generator().manual_seed(0))
    gain = nn.init.calculate_gain("relu")
    for m in enc.modules():
        if isinstance(m, nn.Conv2d):
            w = m.weight
            centre = w[:, :, 1, 1]
            assert torch.count_nonzero(w) == torch.count_nonzero(centre)
            assert m.bias is not None and torch.count_nonzero(m.bias) == 0
            # (out, in) centre with out >= in: orthonormal columns scaled by the ReLU gain.
            eye = torch.eye(centre.shape[1])
            torch.testing.assert_close(centre.T @ centre, gain**2 * eye, atol=1e-5, rtol=0)
    w = enc.head.weight  # (6, 200): orthonormal rows
    torch.testing.assert_close(w @ w.T, torch.eye(6), atol=1e-5, rtol=0)
    assert torch.count_nonzero(enc.head.bias) == 0


def test_init_uses_only_the_given_generator() -> None:
    def build(seed: int) -> Encoder:
        enc = Encoder((3, 16, 16), 6, num_filters=8, num_layers=2)
        init_weights(enc, torch.Generator().manual_seed(seed))
        return enc

    torch.manual_seed(1)
    a = build(3)
    torch.manual_seed(2)
    b = build(3)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_log_std_bounds() -> None:
    raw = torch.tensor([-1e4, -1.0, 0.0, 1.0, 1e4])
    out = squash_log_std(raw, -10.0, 2.0)
    assert out.min() >= -10.0 and out.max() <= 2.0
    assert out[0].item() == pytest.approx(-10.0) and out[-1].item() == pytest.approx(2.0)
    assert out[2].item() == pytest.approx(-4.0)  # midpoint


def test_tanh_gaussian_log_prob_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mu, log_std = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g) * 0.5
    noise = torch.randn(5, 3, generator=g)
    out = tanh_gaussian(mu, log_std, noise)
    dist = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()])
    expected = dist.log_prob(out.action_BA).sum(-1, keepdim=True)
    torch.testing.assert_close(out.log_pi_B1, expected, atol=1e-4, rtol=1e-4)


def test_actor_sample_and_deterministic() -> None:
    actor = Actor(6, 2, 16)
    init_weights(actor, torch.Generator().manual_seed(0))
    z = torch.randn(4, 6)
    det = actor.sample(z, None, deterministic=True)
    mu, log_std = actor(z)
    torch.testing.assert_close(det.action_BA, torch.tanh(mu))
    assert log_std.min() >= -10 and log_std.max() <= 2
    a1 = actor.sample(z, torch.Generator().manual_seed(1)).action_BA
    a2 = actor.sample(z, torch.Generator().manual_seed(1)).action_BA
    assert torch.equal(a1, a2) and a1.abs().max() <= 1.0
    assert len([m for m in actor.trunk if isinstance(m, nn.Linear)]) == 3


def test_critic_double_q() -> None:
    critic = Critic(6, 2, 16)
    q1, q2 = critic(torch.randn(4, 6), torch.rand(4, 2))
    assert q1.shape == q2.shape == (4, 1)
    assert not torch.equal(q1, q2)
    for q in (critic.q1, critic.q2):
        assert [m.out_features for m in q if isinstance(m, nn.Linear)] == [16, 16, 1]


# -- Bilinear: the W of the bilinear similarity (the paper's ablation, as CURL's) ----------------


def test_bilinear_init_is_curls_uniform_from_the_given_generator() -> None:
    m = Bilinear(5)
    global_state = torch.random.get_rng_state()
    init_weights(m, torch.Generator().manual_seed(3))
    assert torch.equal(torch.random.get_rng_state(), global_state)
    # CURL: nn.Parameter(torch.rand(z_dim, z_dim)), U[0, 1) entrywise
    assert torch.equal(m.weight, torch.rand(5, 5, generator=torch.Generator().manual_seed(3)))
    assert m.weight.requires_grad and [n for n, _ in m.named_parameters()] == ["weight"]


def test_bilinear_normalised_init_is_the_identity() -> None:
    m = Bilinear(4, init="identity")
    init_weights(m, torch.Generator().manual_seed(0))
    assert torch.equal(m.weight, torch.eye(4))


D_AUX = 6


def _mvd_aux_loss(mvd: MVDConfig) -> tuple[torch.Tensor, nn.Module | None, list[torch.Tensor]]:
    """MVDAux's paper-variant L^MVD on fixed features, its W initialised from seed 0."""
    g = torch.Generator().manual_seed(7)
    s, p, pn = (torch.tanh(torch.randn(4, 3, D_AUX, generator=g)) for _ in range(3))
    aux = MVDAux(mvd, D_AUX)
    module = aux.build()
    if module is not None:
        init_weights(module, torch.Generator().manual_seed(0))
    inputs = AuxInputs(feats=Features(s, p), next_private_BND=pn)
    return aux.loss(inputs, module, torch.Generator().manual_seed(0)).loss, module, [s, p, pn]


def test_bilinear_differs_from_cosine_at_init_and_bilinear_normalised_does_not() -> None:
    cosine, none, _ = _mvd_aux_loss(MVDConfig())
    assert none is None
    normalised, _, _ = _mvd_aux_loss(MVDConfig(similarity="bilinear_normalised"))
    torch.testing.assert_close(normalised, cosine, rtol=1e-6, atol=0)
    curl, _, _ = _mvd_aux_loss(MVDConfig(similarity="bilinear"))
    assert not torch.isclose(curl, cosine, rtol=1e-2)


def test_bilinear_uses_no_temperature() -> None:
    """CURL's logits qᵀWk are not divided by τ: `mvd.temperature` leaves "bilinear" unchanged."""
    loss, module, (s, p, pn) = _mvd_aux_loss(MVDConfig(similarity="bilinear"))
    assert isinstance(module, Bilinear)
    other, _, _ = _mvd_aux_loss(MVDConfig(similarity="bilinear", temperature=0.5))
    assert torch.equal(loss, other)
    by_hand = mvd_loss_paper(s, p, pn, tau=1.0, similarity="bilinear", W=module.weight)
    torch.testing.assert_close(loss, by_hand.total, rtol=1e-6, atol=0)


def _bilinear_agent(variant: Variant, *, seed: int = 0) -> tuple[Agent, ObsSpec]:
    """A tiny 3-camera MVD agent (tests/agent_helpers.py) with CURL's bilinear similarity."""
    spec = ObsSpec(CAMS3, (3, 16, 16), 2, 0)
    cfg = replace(TINY, mvd=MVDConfig(similarity="bilinear", variant=variant))
    return make_agent(cfg, spec, seed=seed), spec


@pytest.mark.parametrize(("variant", "optimiser"), [("paper", "critic"), ("reference", "aux")])
def test_bilinear_w_is_stepped_by_the_optimiser_of_l_mvd(variant: Variant, optimiser: str) -> None:
    """Paper: the critic Adam sums L^MVD into L_Q (eq. 6); reference: the separate aux Adam."""
    agent, spec = _bilinear_agent(variant)
    module = agent.state.aux
    assert isinstance(module, Bilinear)
    W = module.weight
    owners = [
        name
        for name, opt in agent.state.optimizers.items()
        if any(q is W for group in opt.param_groups for q in group["params"])
    ]
    assert owners == [optimiser]
    before = W.detach().clone()
    agent.update(make_batch(spec))
    assert not torch.equal(W.detach(), before)


def test_bilinear_init_is_reproducible_from_the_agent_seed() -> None:
    def w(seed: int, global_seed: int) -> torch.Tensor:
        torch.manual_seed(global_seed)  # the global RNG must not matter
        agent, _ = _bilinear_agent("paper", seed=seed)
        assert isinstance(agent.state.aux, Bilinear)
        return agent.state.aux.weight.detach().clone()

    first = w(0, 1)
    assert torch.equal(first, w(0, 2))
    assert not torch.equal(first, w(1, 1))
