"""Networks of MVD (paper appendix B.1) and its baselines: encoder (+ extra heads), decoder, actor,
critic, the bilinear W.

The design in full: docs/design/mvd.nets.md.
"""

# Shape-suffixed names (z_shared_BND: batch B, cameras N, features D) and torch's `F`:
# ruff: noqa: N812, N815

from __future__ import annotations

import math
from typing import Literal, NamedTuple, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvd.kernels import conv_input, conv_relu


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """SAC-AE initialisation of every Linear / Conv2d / ConvTranspose2d inside `module`; a
    `Bilinear` W is redrawn by its own init (CURL's U[0, 1) or I) from `generator` too."""
    gain = nn.init.calculate_gain("relu")
    for m in module.modules():
        if isinstance(m, Bilinear):
            m.reset_parameters(generator)
        elif isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, generator=generator)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            # Delta-orthogonal: only the centre tap is non-zero, so at init each conv is an
            # orthogonal 1x1 map of the channels (Xiao et al. 2018).
            k = m.weight.shape[2]
            assert m.weight.shape[2] == m.weight.shape[3], f"square kernels only, {m.weight.shape}"
            with torch.no_grad():
                m.weight.zero_()
                centre = torch.empty_like(m.weight[:, :, k // 2, k // 2])
                nn.init.orthogonal_(centre, gain, generator=generator)
                m.weight[:, :, k // 2, k // 2] = centre
            assert m.bias is not None
            nn.init.zeros_(m.bias)


class Encoder(nn.Module):
    """uint8 (B, C, H, W) in [0, 255] (or float on that scale) -> features (B, D) in (-1, 1).

    `num_layers` 3x3 convs with `num_filters` channels (the first stride 2, ReLU after each),
    then Linear -> LayerNorm -> tanh. The flatten size comes from a dummy forward pass.
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int],
        feature_dim: int,
        *,
        num_filters: int = 32,
        num_layers: int = 4,
        channels_last: bool = False,
    ) -> None:
        super().__init__()
        c, h, w = image_shape
        # Each conv is followed by a ReLU (`conv_relu`: fused into the conv on CPU).
        self.convs = nn.ModuleList(
            [nn.Conv2d(c, num_filters, 3, stride=2)]
            + [nn.Conv2d(num_filters, num_filters, 3, stride=1) for _ in range(num_layers - 1)]
        )
        with torch.no_grad():
            out = self._trunk(torch.zeros(1, c, h, w))
        self.image_shape = image_shape
        self.conv_shape: tuple[int, int, int] = (out.shape[1], out.shape[2], out.shape[3])
        self.first_conv_hw: tuple[int, int] = ((h - 3) // 2 + 1, (w - 3) // 2 + 1)
        self.feature_dim = feature_dim
        self.head = nn.Linear(math.prod(self.conv_shape), feature_dim)
        self.norm = nn.LayerNorm(feature_dim)
        self.channels_last = channels_last
        if channels_last:
            self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def _trunk(self, x: Tensor) -> Tensor:
        for k, conv in enumerate(self.convs):
            # Pixels enter on the 0..255 scale: the 1/255 is folded into the first conv.
            x = conv_relu(cast(nn.Conv2d, conv), x, scale=1.0 / 255.0 if k == 0 else 1.0)
        return x

    def conv_features(self, obs_BCHW: Tensor) -> Tensor:
        """The last conv's activation map (B, F, H', W'), in the dtype and memory layout the
        convs ran in (the input of `head`, and of any `FeatureHead` on this encoder)."""
        assert obs_BCHW.dim() == 4 and tuple(obs_BCHW.shape[1:]) == self.image_shape, (
            f"Encoder expects (B, {self.image_shape}), got {tuple(obs_BCHW.shape)}"
        )
        return self._trunk(conv_input(obs_BCHW, channels_last=self.channels_last))

    def project(self, h_BFHW: Tensor) -> Tensor:
        """This encoder's head on a conv map from `conv_features`."""
        return linear_norm_tanh(h_BFHW, self.head, self.norm)

    def forward(self, obs_BCHW: Tensor) -> Tensor:
        return self.project(self.conv_features(obs_BCHW))


def linear_norm_tanh(h_BFHW: Tensor, linear: nn.Linear, norm: nn.LayerNorm) -> Tensor:
    """tanh(LayerNorm(linear(flatten(h)))): the encoder head on a conv map, flattened in the
    canonical (F, H, W) order whatever the map's memory layout; LayerNorm and tanh in fp32."""
    if h_BFHW.is_contiguous(memory_format=torch.channels_last) and h_BFHW.shape[1] > 1:
        # Flattening NHWC memory in the canonical (C, H, W) order would copy the largest
        # activation; reorder the head's weight columns to (H, W, C) instead (the same map).
        _, c, hh, ww = h_BFHW.shape
        w = linear.weight.view(-1, c, hh, ww).permute(0, 2, 3, 1).reshape(-1, c * hh * ww)
        h = F.linear(h_BFHW.permute(0, 2, 3, 1).flatten(1), w, linear.bias)
    else:
        h = linear(h_BFHW.flatten(1))
    # LayerNorm + tanh in fp32 even under a bf16 autocast: the features feed the losses.
    with torch.autocast(device_type=h.device.type, enabled=False):
        return torch.tanh(norm(h.float()))


class FeatureHead(nn.Module):
    """A second head on an encoder's conv map: Linear -> LayerNorm -> tanh to `out_dim`, like
    `Encoder`'s own (the single-camera actor's head; VIB's pre-bottleneck features)."""

    def __init__(self, encoder: Encoder, out_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(math.prod(encoder.conv_shape), out_dim)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, h_BFHW: Tensor) -> Tensor:
        return linear_norm_tanh(h_BFHW, self.linear, self.norm)


class Decoder(nn.Module):
    """Features (B, Z) -> image (B, C, H, W) in SAC-AE's [-0.5, 0.5] range (no activation).

    Linear -> ReLU -> (num_layers - 1) deconvs 3x3 stride 1 (ReLU) -> deconv 3x3 stride 2, the
    mirror of `Encoder`. The last deconv's output_padding makes the output exactly the input
    size (odd and even sides alike); a dummy pass checks it.
    """

    def __init__(self, in_dim: int, encoder: Encoder, *, channels_last: bool = False) -> None:
        super().__init__()
        c, h, w = encoder.image_shape
        f, hc, wc = encoder.conv_shape
        num_layers = len(encoder.convs)
        h1, w1 = encoder.first_conv_hw
        pad = (h - (2 * (h1 - 1) + 3), w - (2 * (w1 - 1) + 3))
        assert all(p in (0, 1) for p in pad), f"no output_padding reaches {h}x{w}: {pad}"
        self.conv_shape = (f, hc, wc)
        self.image_shape = encoder.image_shape
        self.fc = nn.Linear(in_dim, f * hc * wc)
        self.deconvs = nn.ModuleList(
            [nn.ConvTranspose2d(f, f, 3, stride=1) for _ in range(num_layers - 1)]
        )
        self.out = nn.ConvTranspose2d(f, c, 3, stride=2, output_padding=pad)
        self.channels_last = channels_last
        with torch.no_grad():
            out = self._deconv(torch.zeros(1, *self.conv_shape))
        assert tuple(out.shape[1:]) == self.image_shape, (
            f"decoder output {tuple(out.shape[1:])} != image {self.image_shape}"
        )
        if channels_last:
            self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def _deconv(self, h: Tensor) -> Tensor:
        for deconv in self.deconvs:
            h = conv_relu(cast(nn.ConvTranspose2d, deconv), h)
        result: Tensor = self.out(h)
        return result

    def forward(self, z_BZ: Tensor) -> Tensor:
        c, hh, ww = self.conv_shape
        if not self.channels_last:
            return self._deconv(torch.relu(self.fc(z_BZ)).view(-1, c, hh, ww))
        # The fc's rows reordered from (C, H, W) to (H, W, C): its output is then NHWC memory,
        # i.e. a channels_last (B, C, H, W) view, without copying the activation.
        w = self.fc.weight.view(c, hh, ww, -1).permute(1, 2, 0, 3).reshape(c * hh * ww, -1)
        b = self.fc.bias.view(c, hh, ww).permute(1, 2, 0).reshape(-1)
        h = torch.relu(F.linear(z_BZ, w, b)).view(-1, hh, ww, c).permute(0, 3, 1, 2)
        if torch.is_autocast_enabled(h.device.type):  # the fused deconvs take bf16 inputs
            h = h.to(torch.get_autocast_dtype(h.device.type))
        return self._deconv(h)


def mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """Three Linear layers with ReLU between them (the official code's `hidden_depth=2`)."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, out_dim),
    )


class ActorOutput(NamedTuple):
    action_BA: Tensor
    """tanh-squashed action (sampled, or tanh(mu) when deterministic)."""
    log_pi_B1: Tensor
    """log π(a|z) of that action (for the deterministic action: of the mean, unused)."""


def squash_log_std(raw: Tensor, log_std_min: float, log_std_max: float) -> Tensor:
    """SAC-AE's soft bound: tanh, then rescale (-1, 1) -> (log_std_min, log_std_max)."""
    return log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(raw) + 1.0)


def tanh_gaussian(mu_BA: Tensor, log_std_BA: Tensor, noise_BA: Tensor) -> ActorOutput:
    """a = tanh(mu + std * noise) and its log-density (change of variables through tanh)."""
    u = mu_BA + log_std_BA.exp() * noise_BA
    log_prob = (-0.5 * noise_BA.pow(2) - log_std_BA - 0.5 * math.log(2 * math.pi)).sum(-1)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    log_det = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    return ActorOutput(torch.tanh(u), (log_prob - log_det).unsqueeze(-1))


class Actor(nn.Module):
    """π(a|z): a tanh-squashed Gaussian with log-std softly bounded to [min, max] (SAC-AE)."""

    def __init__(
        self,
        in_dim: int,
        action_dim: int,
        hidden_dim: int,
        log_std_min: float = -10.0,
        log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        self.trunk = mlp(in_dim, hidden_dim, 2 * action_dim)
        self.action_dim = action_dim
        self.log_std_bounds = (log_std_min, log_std_max)

    def forward(self, z_BZ: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, log_std), each (B, A)."""
        mu, raw = self.trunk(z_BZ).chunk(2, dim=-1)
        return mu, squash_log_std(raw, *self.log_std_bounds)

    def sample(
        self, z_BZ: Tensor, generator: torch.Generator | None, *, deterministic: bool = False
    ) -> ActorOutput:
        mu, log_std = self(z_BZ)
        if deterministic:
            return tanh_gaussian(mu, log_std, torch.zeros_like(mu))
        noise = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return tanh_gaussian(mu, log_std, noise)


class Critic(nn.Module):
    """Double Q: Q1(z, a), Q2(z, a), each a 3-layer MLP on cat(z, a)."""

    def __init__(self, in_dim: int, action_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.q1 = mlp(in_dim + action_dim, hidden_dim, 1)
        self.q2 = mlp(in_dim + action_dim, hidden_dim, 1)

    def forward(self, z_BZ: Tensor, action_BA: Tensor) -> tuple[Tensor, Tensor]:
        assert z_BZ.shape[0] == action_BA.shape[0], f"z {z_BZ.shape} vs action {action_BA.shape}"
        x = torch.cat([z_BZ, action_BA], dim=-1)
        return self.q1(x), self.q2(x)


class Bilinear(nn.Module):
    """The learned W (D, D) of the bilinear InfoNCE similarity qᵀWk (the paper's ablation).

    init="uniform": W ~ U[0, 1) entrywise, CURL's `nn.Parameter(torch.rand(z_dim, z_dim))`
    (MishaLaskin/curl `curl_sac.py`), for its unnormalised qᵀWk. init="identity": W = I, for
    q̂ᵀWk̂ on unit vectors, which then starts equal to the cosine similarity.
    The constructor draws from the global RNG, as torch's modules do; `init_weights` redraws W
    from its explicit generator through `reset_parameters`.
    """

    def __init__(self, dim: int, init: Literal["uniform", "identity"] = "uniform") -> None:
        super().__init__()
        if init not in ("uniform", "identity"):
            raise ValueError(f"init={init!r}: allowed 'uniform', 'identity'")
        self.init = init
        self.weight = nn.Parameter(torch.empty(dim, dim))
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        w = self.weight
        with torch.no_grad():
            if self.init == "identity":
                w.copy_(torch.eye(w.shape[0]))
            else:
                dev = w.device if generator is None else generator.device
                w.copy_(torch.rand(w.shape, generator=generator, device=dev, dtype=w.dtype))


__all__ = [
    "Actor",
    "ActorOutput",
    "Bilinear",
    "Critic",
    "Decoder",
    "Encoder",
    "FeatureHead",
    "init_weights",
    "linear_norm_tanh",
    "mlp",
    "squash_log_std",
    "tanh_gaussian",
]
