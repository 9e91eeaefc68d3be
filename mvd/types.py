"""The small vocabulary shared by replay, agents, actors and the learner.

`ObsSpec` describes what a policy sees; `Batch` is what the replay buffer hands to an update.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ObsSpec:
    """Shapes of one observation, from the env (see `mvd.envs.obs_spec`)."""

    cameras: tuple[str, ...]
    """Training cameras, in a fixed order (the index of a camera is its position here)."""
    image_shape: tuple[int, int, int]
    """(3 * frame_stack, H, W) per camera, uint8."""
    action_dim: int
    proprio_dim: int = 0
    """0 when the run does not use proprio."""

    @property
    def frame_stack(self) -> int:
        return self.image_shape[0] // 3


@dataclass(frozen=True)
class Batch:
    """A sampled batch, ready for an update (all tensors on the same device).

    obs / next_obs: camera -> uint8 (B, 3 * frame_stack, H, W), frames oldest first.
    reward (B, 1); not_done (B, 1) is 0 only where the episode *terminated* (a truncated
    episode still bootstraps from its final observation).
    """

    obs: dict[str, torch.Tensor]
    next_obs: dict[str, torch.Tensor]
    action: torch.Tensor
    reward: torch.Tensor
    not_done: torch.Tensor
    proprio: torch.Tensor | None = None
    next_proprio: torch.Tensor | None = None

    @property
    def size(self) -> int:
        return int(self.action.shape[0])


def random_batch(spec: ObsSpec, size: int, seed: int, *, reward_shift: float = 0.0) -> Batch:
    """A batch of `size` random transitions of `spec` from a seeded generator (tests, benchmarks
    and the golden update): uint8 images, actions in [-1, 1), rewards in [shift, shift + 1),
    nothing terminated. The same arguments give the same tensors."""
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
        reward=torch.rand(size, 1, generator=g) + reward_shift,
        not_done=torch.ones(size, 1),
        proprio=torch.rand(size, P, generator=g) if P else None,
        next_proprio=torch.rand(size, P, generator=g) if P else None,
    )
