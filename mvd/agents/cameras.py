"""Which cameras build z = (s^{c_i}, p^{c_j}) (paper section 4.3).

The design in full: docs/design/mvd.agents.cameras.md.
"""

# Shape-suffixed field names (z_shared_BND: batch B, cameras N, features D):
# ruff: noqa: N815

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class CameraPick:
    """Per-sample camera indices (positions in `ObsSpec.cameras`)."""

    shared_B: Tensor
    """Camera of the shared part s, int64 (B,)."""
    private_B: Tensor
    """Camera of the private part p, int64 (B,)."""

    def repeat(self, views: int) -> CameraPick:
        """The same pick for `views` stacked copies of the batch (view-major, as (V*B,))."""
        if views == 1:
            return self
        return CameraPick(self.shared_B.repeat(views), self.private_B.repeat(views))


def draw_cameras(
    batch: int,
    available: Sequence[int],
    generator: torch.Generator,
    device: torch.device | str = "cpu",
) -> CameraPick:
    """i_b, j_b ~ Uniform(available), independent, for each of `batch` samples."""
    assert len(available) >= 1, "no camera available"
    avail = torch.as_tensor(list(available), dtype=torch.long, device=device)
    if len(avail) == 1:
        fixed = avail.expand(batch).clone()
        return CameraPick(fixed, fixed)
    draws_2B = torch.randint(len(avail), (2, batch), generator=generator, device=device)
    return CameraPick(avail[draws_2B[0]], avail[draws_2B[1]])


def gather_cameras(features_BND: Tensor, camera_B: Tensor) -> Tensor:
    """features_BND[b, camera_B[b]] -> (B, D)."""
    B, _, D = features_BND.shape
    assert camera_B.shape == (B,), f"camera {tuple(camera_B.shape)} vs features {(B, D)}"
    return features_BND.gather(1, camera_B.view(B, 1, 1).expand(B, 1, D)).squeeze(1)


__all__ = ["CameraPick", "draw_cameras", "gather_cameras"]
