"""What an update reports: `UpdateStats` (0-d tensors, no host sync) and `LossTerms` (tests)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from mvd.agents.aux import AuxOutput
from mvd.losses import ReconLoss


@dataclass(frozen=True)
class UpdateStats:
    """Scalars of one update as 0-d tensors (no host sync); NaN = not computed this update."""

    critic_loss: Tensor
    actor_loss: Tensor
    alpha_loss: Tensor
    alpha: Tensor
    entropy: Tensor
    """-mean log π of the actor step's actions."""
    q1: Tensor
    q2: Tensor
    target_q: Tensor
    aux_loss: Tensor
    """The weighted auxiliary loss: mvd.weight * L^MVD, or vib_beta * KL."""
    mvd_shared: Tensor
    mvd_private: Tensor
    recon_loss: Tensor
    """Decoder MSE (without the latent penalty)."""
    vib_kl: Tensor

    def to_floats(self) -> dict[str, float]:
        """Host floats for logging (one sync); NaN entries (not computed) are left out."""
        values = torch.stack([getattr(self, f.name).detach().float().cpu() for f in fields(self)])
        return {
            f.name: v
            for f, v in zip(fields(self), values.tolist(), strict=True)
            if not math.isnan(v)
        }


@dataclass(frozen=True)
class LossTerms:
    """Every loss of one update from one shared encoding, with graphs, before any step.

    `Agent.loss_terms` returns it for tests and diagnostics (gradient-flow checks).
    """

    critic: Tensor
    actor: Tensor
    alpha: Tensor
    aux: AuxOutput | None
    recon: ReconLoss | None


__all__ = ["LossTerms", "UpdateStats"]
