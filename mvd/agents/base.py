"""The base RL algorithm as a strategy: how observations are viewed and what it adds to SAC.

`SacAE` (Panda in the paper) and `DrQ` (MetaWorld) share the SAC losses of `mvd.losses`; they
differ in the views of a batch (none vs random shifts), in which observation the actor sees and
in the decoder (SAC-AE only).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from contextlib import AbstractContextManager

import torch
from torch import Tensor

from mvd.losses import ReconLoss
from mvd.nets import Decoder, Encoder

Autocast = Callable[[], AbstractContextManager[object]]


class BaseAlgorithm(ABC):
    obs_views: int = 1
    """M: views of o_t in the critic loss (summed over)."""
    next_views: int = 1
    """K: views of o_{t+1} in the target (averaged over)."""
    actor_on_unaugmented: bool = False
    """True: the actor step encodes the raw o_t (DrQ per the paper); False: reuses view 0."""

    @abstractmethod
    def augment(
        self, obs_BNCHW: Tensor, next_obs_BNCHW: Tensor, generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        """(obs views (M*B, N, C, H, W), next-obs views (K*B, N, C, H, W)), view-major."""

    def build_decoder(
        self, in_dim: int, encoder: Encoder, *, channels_last: bool
    ) -> Decoder | None:
        return None

    def reconstruction(
        self,
        decoder: Decoder,
        inputs_BNZ: Tensor,
        obs_BNCHW: Tensor,
        generator: torch.Generator,
        autocast: Autocast,
    ) -> ReconLoss:
        raise RuntimeError(f"{type(self).__name__} has no decoder")


__all__ = ["Autocast", "BaseAlgorithm"]
