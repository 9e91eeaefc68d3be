"""Auxiliary representation losses as strategies: MVD, MVD-SharedOnly, VIB, none.

The design in full: docs/design/mvd.agents.aux.md.
"""

# Shape-suffixed field names (z_shared_BND: batch B, cameras N, features D):
# ruff: noqa: N815

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mvd.agents.representation import Features
from mvd.config import AgentConfig, MVDConfig
from mvd.losses import mvd_loss_paper, mvd_loss_reference, vib_loss
from mvd.nets import Bilinear


@dataclass(frozen=True)
class AuxInputs:
    """What an auxiliary loss sees of one update (view 0 of the batch)."""

    feats: Features
    """Online features of o_t, with gradient."""
    next_private_BND: Tensor | None = None
    """Online p_{t+1}, with gradient (paper variant)."""
    keys: Features | None = None
    """EMA key features of o_t, no gradient (reference variant)."""
    next_private_keys_BND: Tensor | None = None
    """EMA key p_{t+1}, no gradient (reference variant)."""


@dataclass(frozen=True)
class AuxOutput:
    loss: Tensor
    """The weighted loss added to (or stepped beside) the RL loss."""
    mvd_shared: Tensor | None = None
    mvd_private: Tensor | None = None
    vib_kl: Tensor | None = None


class Auxiliary(ABC):
    enabled: bool = True
    """False for `NoAux` (no loss ever)."""
    needs_next_private: bool = False
    needs_keys: bool = False
    separate_optimizer: bool = False
    """True: stepped by its own Adam instead of being summed into the RL loss."""
    every: int = 1

    def build(self) -> nn.Module | None:
        """Extra trainable parameters of the loss (None: none)."""
        return None

    def active(self, step: int) -> bool:
        return step % self.every == 0

    @abstractmethod
    def loss(
        self, inputs: AuxInputs, module: nn.Module | None, generator: torch.Generator
    ) -> AuxOutput: ...


class NoAux(Auxiliary):
    """randomised / single: RL loss only."""

    enabled = False

    def active(self, step: int) -> bool:
        return False

    def loss(
        self, inputs: AuxInputs, module: nn.Module | None, generator: torch.Generator
    ) -> AuxOutput:
        raise RuntimeError("NoAux has no loss")


class MVDAux(Auxiliary):
    """L^MVD (eqs. 3-5), either variant; `shared_only` = MVD-SharedOnly.

    `mvd.similarity` (the paper's ablation swaps sim(q, k) of eq. 2, citing CURL):
      "cosine": the method, τ = `mvd.temperature`;
      "bilinear": CURL's logits qᵀWk, unnormalised, W (D, D) learned from CURL's U[0, 1) init
        (`nets.Bilinear`), with **no temperature** (τ = 1, `mvd.temperature` unused), as CURL
        (why: docs/design/mvd.agents.aux.md);
      "bilinear_normalised": q̂ᵀWk̂ on unit vectors, W from I (starts equal to "cosine"), τ =
        `mvd.temperature`.
    W belongs to `build()`'s module: stepped with L^MVD (the critic Adam in the paper variant,
    the aux Adam in the reference one); `init_weights(module, generator)` draws its init.
    """

    def __init__(self, cfg: MVDConfig, dim: int, *, shared_only: bool = False) -> None:
        self.cfg = cfg
        self.dim = dim
        self.shared_only = shared_only
        self.every = cfg.update_every
        self.needs_keys = cfg.variant == "reference"
        self.needs_next_private = cfg.variant == "paper" and not shared_only
        self.separate_optimizer = cfg.variant == "reference"

    def build(self) -> nn.Module | None:
        s = self.cfg.similarity
        if s == "cosine":
            return None
        return Bilinear(self.dim, init="uniform" if s == "bilinear" else "identity")

    def loss(
        self, inputs: AuxInputs, module: nn.Module | None, generator: torch.Generator
    ) -> AuxOutput:
        c = self.cfg
        f = inputs.feats
        assert f.shared_BND is not None
        N = f.shared_BND.shape[1]
        tau = 1.0 if c.similarity == "bilinear" else c.temperature  # CURL: no τ
        W = module.weight if isinstance(module, Bilinear) else None
        shn, prn = c.shared_negatives, c.private_negatives and not self.shared_only
        p = None if self.shared_only else f.private_BND
        if c.variant == "paper":
            p_next = None if self.shared_only else inputs.next_private_BND
            out = mvd_loss_paper(
                f.shared_BND,
                p,
                p_next,
                tau=tau,
                shared_negatives=shn,
                private_negatives=prn,
                similarity=c.similarity,
                W=W,
            )
        else:
            keys = inputs.keys
            assert keys is not None and keys.shared_BND is not None, "the keys' features"
            positive = int(torch.randint(N, (1,), generator=generator, device=generator.device))
            out = mvd_loss_reference(
                f.shared_BND,
                p,
                keys.shared_BND,
                None if self.shared_only else keys.private_BND,
                None if self.shared_only else inputs.next_private_keys_BND,
                positive=positive,
                tau=tau,
                shared_negatives=shn,
                private_negatives=prn,
                similarity=c.similarity,
                W=W,
            )
        return AuxOutput(c.weight * out.total, mvd_shared=out.shared, mvd_private=out.private)


class VIBAux(Auxiliary):
    """beta * KL(q(u|o^{third person}) || N(0, I))."""

    def __init__(self, beta: float) -> None:
        self.beta = beta

    def loss(
        self, inputs: AuxInputs, module: nn.Module | None, generator: torch.Generator
    ) -> AuxOutput:
        f = inputs.feats
        assert f.mu_BKD is not None and f.log_std_BKD is not None
        out = vib_loss(f.mu_BKD, f.log_std_BKD, beta=self.beta)
        return AuxOutput(out.total, vib_kl=out.kl)


def make_auxiliary(cfg: AgentConfig) -> Auxiliary:
    """The auxiliary strategy of `cfg.method`."""
    if cfg.method == "mvd":
        return MVDAux(cfg.mvd, cfg.feature_dim)
    if cfg.method == "mvd_shared_only":
        return MVDAux(cfg.mvd, cfg.shared_only_dim or 2 * cfg.feature_dim, shared_only=True)
    if cfg.method == "vib":
        return VIBAux(cfg.vib_beta)
    return NoAux()


__all__ = ["AuxInputs", "AuxOutput", "Auxiliary", "MVDAux", "NoAux", "VIBAux", "make_auxiliary"]
