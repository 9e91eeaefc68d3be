"""`Agent.update` against the readable reference (`mvd.agents.reference_update`: every loss
encodes the batch again, one plain Adam per loss of SAC-AE's and the official code's structure):
every parameter moves the same, several updates on; and which optimiser steps which loss, so
that no loss vanishes in another's step (issue 13)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from agent_helpers import CAMS3, TINY, make_batch
from torch import Tensor, nn

from mvd.agents import Agent, make_agent
from mvd.agents.reference_update import reference_optimizers, reference_update
from mvd.config import Method, MVDConfig
from mvd.types import ObsSpec


def _spec(method: str) -> ObsSpec:
    return ObsSpec(CAMS3[:1] if method == "single" else CAMS3, (3, 16, 16), 2)


def _params(*mods: nn.Module | None) -> list[nn.Parameter]:
    return [p for m in mods if m is not None for p in m.parameters()]


def _adam_step(params: list[nn.Parameter], grads: tuple[Tensor | None, ...], **kw: object) -> None:
    opt = torch.optim.Adam(params, foreach=False, fused=False, **kw)  # type: ignore[arg-type]
    for p, g in zip(params, grads, strict=True):
        p.grad = g
    opt.step()
    for p in params:
        p.grad = None


CASES = {
    "sac_ae+mvd paper": replace(TINY, method="mvd"),
    "sac_ae+mvd reference": replace(TINY, method="mvd", mvd=MVDConfig(variant="reference")),
    "sac_ae single": replace(TINY, method="single"),
    "drq+mvd paper": replace(TINY, method="mvd", base="drq"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_update_equals_the_readable_reference(name: str) -> None:
    """Three updates (the actor, decoder and target schedules of TINY come round): the same
    parameters everywhere, targets and α included."""
    cfg = CASES[name]
    spec = _spec(cfg.method)
    agent, ref = make_agent(cfg, spec, seed=3), make_agent(cfg, spec, seed=3)
    opts = reference_optimizers(ref)
    for k in range(3):
        batch = make_batch(spec, seed=k)
        agent.update(batch)
        reference_update(ref, batch, opts)
    for group, got in agent.parameter_groups().items():
        want = ref.parameter_groups()[group]
        for i, (p, q) in enumerate(zip(got, want, strict=True)):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=f"{name} {group}[{i}]")


def test_the_reference_would_catch_one_summed_adam() -> None:
    """Sanity of the test above: the pre-fix structure (L_rec summed into the critic's Adam)
    moves the encoders differently from the reference by a large margin."""
    cfg = CASES["sac_ae single"]
    spec = _spec("single")
    batch = make_batch(spec)
    summed, ref = make_agent(cfg, spec, seed=3), make_agent(cfg, spec, seed=3)
    st = summed.state
    terms = summed.loss_terms(batch)
    assert terms.recon is not None
    enc, crit = summed.parameter_groups()["encoders"], _params(st.critic)
    g = torch.autograd.grad(terms.critic + terms.recon.total, crit + enc)
    _adam_step(crit + enc, g, lr=cfg.lr)
    reference_update(ref, batch, reference_optimizers(ref))
    diff = max(
        float((p - q).detach().abs().max())
        for p, q in zip(
            summed.parameter_groups()["encoders"], ref.parameter_groups()["encoders"], strict=True
        )
    )
    assert diff > 0.5 * cfg.lr


@pytest.mark.parametrize("method", ["mvd", "single"])
def test_reconstruction_alone_moves_the_encoders_by_a_full_adam_step(method: Method) -> None:
    """With every other optimiser frozen (lr 0), one update still moves each encoder weight that
    L_rec reaches by ~lr (Adam's first step is lr · g/|g|): the reconstruction has a normalised
    step of its own. Summed into the critic's Adam it moved them by ~1e-4 of that."""
    cfg = replace(TINY, method=method)
    spec = _spec(method)
    agent = make_agent(cfg, spec, seed=0)
    for name, opt in agent.state.optimizers.items():
        if name not in ("encoder", "decoder"):
            for group in opt.param_groups:
                group["lr"] = 0.0
    enc = _params(agent.state.encoders)
    before = [p.detach().clone() for p in enc]
    agent.update(make_batch(spec))
    conv_w = [
        (p, b)
        for p, b in zip(enc, before, strict=True)
        if p.dim() == 4  # conv weights: every tap reached (the init zeroes only off-centre taps)
    ]
    assert conv_w
    moved = torch.cat([(p.detach() - b).abs().flatten() for p, b in conv_w])
    reached = moved[moved > 0]
    assert reached.numel() > 0.5 * moved.numel()
    assert torch.median(reached) == pytest.approx(cfg.lr, rel=0.05)


def _reached(agent: Agent, loss: Tensor) -> set[str]:
    groups = agent.parameter_groups()
    for ps in groups.values():
        for p in ps:
            p.grad = None
    loss.backward(retain_graph=True)
    out = {
        k
        for k, ps in groups.items()
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)
    }
    for ps in groups.values():
        for p in ps:
            p.grad = None
    return out


@pytest.mark.parametrize("name", [k for k, c in CASES.items() if c.base == "sac_ae"])
def test_each_loss_reaches_only_what_its_optimiser_steps(name: str) -> None:
    """Per-loss gradient isolation (TorchRL style) and the optimisers' parameter sets."""
    cfg = CASES[name]
    spec = _spec(cfg.method)
    agent = make_agent(cfg, spec, seed=0)
    groups = agent.parameter_groups()
    owned = {
        opt_name: {id(p) for g in opt.param_groups for p in g["params"]}
        for opt_name, opt in agent.state.optimizers.items()
    }

    def ids(*names: str) -> set[int]:
        return {id(p) for n in names for p in groups.get(n, [])}

    assert owned["critic"] == ids("critic", "encoders")
    assert owned["encoder"] == ids("encoders")
    assert owned["decoder"] == ids("decoder")
    assert owned["actor"] == ids("actor", "actor_head")  # single: its own encoder head
    reference = cfg.method == "mvd" and cfg.mvd.variant == "reference"
    assert ("aux" in owned) == reference
    if reference:
        assert owned["aux"] == ids("encoders", "aux")

    terms = agent.loss_terms(make_batch(spec))
    assert terms.recon is not None
    assert _reached(agent, terms.critic) == {"critic", "encoders"}
    assert _reached(agent, terms.recon.total) == {"encoders", "decoder"}
    # never the critic's encoders (detached); single: the actor's own head on detached convs
    own = {"actor_head"} if cfg.method == "single" else set()
    assert _reached(agent, terms.actor) == {"actor", "critic"} | own
    assert _reached(agent, terms.alpha) == {"log_alpha"}
    if cfg.method == "mvd":
        assert terms.aux is not None
        assert _reached(agent, terms.aux.loss) == {"encoders"}
