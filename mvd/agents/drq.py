"""DrQ (Yarats et al. 2021): random-shift augmentation, K target and M critic views, no decoder.

Four independent shifts per sample as the official DrQ (obs, obs_aug, next, next_aug for
K = M = 2); each shift is the SAME for every camera and frame of a sample (as the reference's
kornia crop over stacked channels). The actor uses the unaugmented o_t (the paper's appendix A;
the reference code gave it the augmented one).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from mvd.agents.base import BaseAlgorithm


def random_shift(obs_BNCHW: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """Pad by `pad` (replicating the border) and crop back at a random offset per sample.

    ReplicationPad2d(pad) + RandomCrop, as DrQ, on the uint8 images. On CPU one padded copy and
    a crop per sample (4x faster than a gather); elsewhere a gather with clamped indices (no
    host sync). Offsets (dy, dx) in [0, 2 pad] come from `generator`, one pair per sample.
    """
    if pad == 0:
        return obs_BNCHW
    B, N, C, H, W = obs_BNCHW.shape
    dev = obs_BNCHW.device
    offsets_B2 = torch.randint(0, 2 * pad + 1, (B, 2), generator=generator, device=dev)
    x = obs_BNCHW.reshape(B, N * C, H, W)
    if dev.type == "cpu":
        padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
        out = torch.empty_like(x)
        for b, (dy, dx) in enumerate(offsets_B2.tolist()):
            out[b] = padded[b, :, dy : dy + H, dx : dx + W]
        return out.view(B, N, C, H, W)
    rows_BH = (torch.arange(H, device=dev) + offsets_B2[:, :1] - pad).clamp_(0, H - 1)
    cols_BW = (torch.arange(W, device=dev) + offsets_B2[:, 1:] - pad).clamp_(0, W - 1)
    x = x.gather(2, rows_BH.view(B, 1, H, 1).expand(B, N * C, H, W))
    x = x.gather(3, cols_BW.view(B, 1, 1, W).expand(B, N * C, H, W))
    return x.view(B, N, C, H, W)


class DrQ(BaseAlgorithm):
    actor_on_unaugmented = True

    def __init__(self, *, pad: int, k: int, m: int) -> None:
        self.pad = pad
        self.next_views = k
        self.obs_views = m

    def augment(
        self, obs_BNCHW: Tensor, next_obs_BNCHW: Tensor, generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        obs = [random_shift(obs_BNCHW, self.pad, generator) for _ in range(self.obs_views)]
        nxt = [random_shift(next_obs_BNCHW, self.pad, generator) for _ in range(self.next_views)]
        return torch.cat(obs), torch.cat(nxt)


__all__ = ["DrQ", "random_shift"]
