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

    def to(self, device: torch.device | str, *, non_blocking: bool = False) -> Batch:
        """The batch on `device`. `non_blocking` to a CUDA device: each tensor is first copied
        into pinned (page-locked) memory, so that its host-to-device copy runs asynchronously
        (on the caller's current stream: the learner's prefetch stream)."""
        pin = non_blocking and torch.device(device).type == "cuda"

        def move(t: torch.Tensor) -> torch.Tensor:
            return (t.pin_memory() if pin else t).to(device, non_blocking=non_blocking)

        def maybe(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else move(t)

        return Batch(
            obs={c: move(t) for c, t in self.obs.items()},
            next_obs={c: move(t) for c, t in self.next_obs.items()},
            action=move(self.action),
            reward=move(self.reward),
            not_done=move(self.not_done),
            proprio=maybe(self.proprio),
            next_proprio=maybe(self.next_proprio),
        )

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor of the batch (to mark them used by a CUDA stream)."""
        ts = [*self.obs.values(), *self.next_obs.values(), self.action, self.reward, self.not_done]
        return ts + [t for t in (self.proprio, self.next_proprio) if t is not None]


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
