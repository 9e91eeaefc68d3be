"""Tiny agent settings and random batches shared by the agent tests."""

from __future__ import annotations

import torch

from mvd.config import AgentConfig
from mvd.types import Batch, ObsSpec

TINY = AgentConfig(
    hidden_dim=32,
    feature_dim=8,
    num_filters=8,
    num_conv_layers=2,
    batch_size=8,
    precision="float32",
    channels_last=False,
)
CAMS3 = ("first_person", "third_person_front", "third_person_side")
B = 8


def make_batch(spec: ObsSpec, seed: int = 0, size: int = B) -> Batch:
    g = torch.Generator().manual_seed(seed)

    def images() -> dict[str, torch.Tensor]:
        return {
            c: torch.randint(0, 256, (size, *spec.image_shape), dtype=torch.uint8, generator=g)
            for c in spec.cameras
        }

    P = spec.proprio_dim
    return Batch(
        obs=images(),
        next_obs=images(),
        action=torch.rand(size, spec.action_dim, generator=g) * 2 - 1,
        reward=torch.rand(size, 1, generator=g),
        not_done=torch.ones(size, 1),
        proprio=torch.rand(size, P, generator=g) if P else None,
        next_proprio=torch.rand(size, P, generator=g) if P else None,
    )
