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
