"""SAC-AE (Yarats et al. 2021): SAC plus a decoder trained with a reconstruction loss.

Camera n of a sample is reconstructed from the representation's per-camera decoder input
(MVD: (s^{c_i}, p^{c_n})), against SAC-AE's 5-bit target with dequantisation noise in
[-0.5, 0.5]; loss = MSE + decoder_latent_lambda * latent L2. As in SAC-AE and the official MVD
code the reconstruction has optimisers of its own: an encoder Adam (all encoder parameters) and
the decoder Adam (weight decay), both stepped on this loss alone (`mvd.agents.agent`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mvd.agents.base import Autocast, BaseAlgorithm
from mvd.losses import ReconLoss, reconstruction_loss
from mvd.nets import Decoder, Encoder


def preprocess_target(obs_uint8: Tensor, generator: torch.Generator, bits: int = 5) -> Tensor:
    """SAC-AE's decoder target: quantise to `bits` bits, add U(0, 1/2^bits) noise, shift by -0.5.

    The dequantisation noise is drawn as uint8 (the centres of 256 sub-bins of a bin): 3x
    cheaper to generate than float uniforms, and finer than bf16 resolves the target anyway.
    """
    assert obs_uint8.dtype == torch.uint8, f"uint8 images expected, got {obs_uint8.dtype}"
    scale = 1.0 / (256 * 2**bits)
    noise = torch.randint(
        0, 256, obs_uint8.shape, generator=generator, device=obs_uint8.device, dtype=torch.uint8
    )
    # (floor(x / 2^(8-bits)) + (noise + 0.5) / 256) / 2^bits - 0.5, in integers up to the end.
    fine = (obs_uint8 >> (8 - bits)).to(torch.int16) * 256 + noise
    return fine.float().mul_(scale).add_(0.5 * scale - 0.5)


class SacAE(BaseAlgorithm):
    def __init__(self, *, latent_lambda: float) -> None:
        self.latent_lambda = latent_lambda

    def augment(
        self, obs_BNCHW: Tensor, next_obs_BNCHW: Tensor, generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        return obs_BNCHW, next_obs_BNCHW

    def build_decoder(
        self, in_dim: int, encoder: Encoder, *, channels_last: bool
    ) -> Decoder | None:
        return Decoder(in_dim, encoder, channels_last=channels_last)

    def reconstruction(
        self,
        decoder: Decoder,
        inputs_BNZ: Tensor,
        obs_BNCHW: Tensor,
        generator: torch.Generator,
        autocast: Autocast,
    ) -> ReconLoss:
        B, N, Z = inputs_BNZ.shape
        latent = inputs_BNZ.reshape(B * N, Z)
        with autocast():
            rec = decoder(latent)
        target = preprocess_target(obs_BNCHW.reshape(B * N, *obs_BNCHW.shape[2:]), generator)
        return reconstruction_loss(rec, target, latent, latent_lambda=self.latent_lambda)


__all__ = ["SacAE", "preprocess_target"]
