"""How each method turns camera images into the RL input z (strategies, one per family).

The design in full: docs/design/mvd.agents.representation.md.
"""

# Shape-suffixed field names (z_shared_BND: batch B, cameras N, features D):
# ruff: noqa: N815

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor, nn

from mvd.agents.cameras import CameraPick, draw_cameras, gather_cameras
from mvd.config import AgentConfig
from mvd.nets import Encoder, FeatureHead
from mvd.types import ObsSpec


@dataclass(frozen=True)
class Features:
    """Per-camera encoder outputs of a batch; parts not computed are None."""

    shared_BND: Tensor | None
    """s (SharedPrivate), the only encoder's output (SharedOnly), each camera's slot of z
    (VIBConcat: sampled or mean for the bottlenecked cameras)."""
    private_BND: Tensor | None = None
    """p (SharedPrivate only)."""
    mu_BKD: Tensor | None = None
    """VIB: bottleneck means of the K third-person cameras."""
    log_std_BKD: Tensor | None = None
    recon_BND: Tensor | None = None
    """VIB with a decoder: the pre-bottleneck features the decoder reconstructs camera n from."""
    actor_BND: Tensor | None = None
    """The actor's own head on the detached conv map (`agent.actor_head` 'own'): gradient
    into that head only."""

    def view(self, index: slice) -> Features:
        """The features of a slice of the (view-stacked) batch."""

        def cut(t: Tensor | None) -> Tensor | None:
            return None if t is None else t[index]

        return Features(
            cut(self.shared_BND),
            cut(self.private_BND),
            cut(self.mu_BKD),
            cut(self.log_std_BKD),
            cut(self.recon_BND),
            cut(self.actor_BND),
        )

    def detach(self) -> Features:
        def d(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.detach()

        return Features(
            d(self.shared_BND),
            d(self.private_BND),
            d(self.mu_BKD),
            d(self.log_std_BKD),
            d(self.recon_BND),
            d(self.actor_BND),
        )


def _encode_cameras(encoder: nn.Module, obs_BNCHW: Tensor) -> Tensor:
    B, N = obs_BNCHW.shape[:2]
    return encoder(obs_BNCHW.reshape(B * N, *obs_BNCHW.shape[2:])).view(B, N, -1)


class Representation(ABC):
    """Strategy: the encoder modules of a method and how z is built from their outputs."""

    z_dim: int
    """Size of z (before proprio)."""
    decoder_in_dim: int
    """Size of the per-camera vector the SAC-AE decoder reconstructs camera n from."""
    has_private: bool = False
    own_actor_head: bool = False
    """The actor reads its own head (module "actor_head") instead of the critic's z."""

    def __init__(self, cfg: AgentConfig, spec: ObsSpec) -> None:
        self.cfg = cfg
        self.spec = spec
        self.num_cameras = len(spec.cameras)

    def actor_modules(self, nets: nn.ModuleDict) -> list[nn.Module]:
        """Encoder modules trained by the actor loss (its own head), none by the critic's."""
        return [nets["actor_head"]] if self.own_actor_head else []

    def compose_actor(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        """The actor's z: the critic's z, detached (the actor loss never reaches the
        encoders), or its own head's (gradient into that head only)."""
        return self.compose(nets, feats, pick).detach()

    def _encoder(self, dim: int, channels_last: bool) -> Encoder:
        return Encoder(
            self.spec.image_shape,
            dim,
            num_filters=self.cfg.num_filters,
            num_layers=self.cfg.num_conv_layers,
            channels_last=channels_last,
        )

    @abstractmethod
    def build(self, *, channels_last: bool = False) -> nn.ModuleDict:
        """The online encoder modules (the target/key copies are deep copies of these)."""

    @abstractmethod
    def encode(
        self,
        nets: nn.ModuleDict,
        obs_BNCHW: Tensor,
        *,
        shared: bool = True,
        private: bool = True,
        noise: torch.Generator | None = None,
        actor: bool = True,
    ) -> Features:
        """Encode every camera of a batch; `noise` = sample the VIB bottleneck with it;
        `actor` = also the actor's own head (where there is one)."""

    def draw(self, batch: int, generator: torch.Generator, device: torch.device) -> CameraPick:
        """The per-sample cameras of an update (all cameras available)."""
        return draw_cameras(batch, range(self.num_cameras), generator, device)

    @abstractmethod
    def compose(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        """z (B, z_dim) from the features and the camera pick."""

    @abstractmethod
    def decoder_inputs(self, feats: Features, pick: CameraPick) -> Tensor:
        """(B, N, decoder_in_dim): the vector from which camera n's image is reconstructed."""

    @abstractmethod
    def represent(
        self,
        nets: nn.ModuleDict,
        images: Mapping[int, Tensor],
        generator: torch.Generator,
        *,
        deterministic: bool = False,
    ) -> Tensor:
        """z (1, z_dim) at act time from the available cameras' images {index: (1, C, H, W)};
        `deterministic`: no sampled noise in z (VIB's mean; the camera draw stays)."""


class SharedPrivate(Representation):
    """mvd / randomised: s = f_θ(o^c), p = g_φ(o^c); z = (s^{c_i}, p^{c_j})."""

    has_private = True

    def __init__(self, cfg: AgentConfig, spec: ObsSpec) -> None:
        super().__init__(cfg, spec)
        self.z_dim = 2 * cfg.feature_dim
        self.decoder_in_dim = 2 * cfg.feature_dim

    def build(self, *, channels_last: bool = False) -> nn.ModuleDict:
        d = self.cfg.feature_dim
        return nn.ModuleDict(
            {"shared": self._encoder(d, channels_last), "private": self._encoder(d, channels_last)}
        )

    def encode(
        self,
        nets: nn.ModuleDict,
        obs_BNCHW: Tensor,
        *,
        shared: bool = True,
        private: bool = True,
        noise: torch.Generator | None = None,
        actor: bool = True,
    ) -> Features:
        s = _encode_cameras(nets["shared"], obs_BNCHW) if shared else None
        p = _encode_cameras(nets["private"], obs_BNCHW) if private else None
        return Features(s, p)

    def compose(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        assert feats.shared_BND is not None and feats.private_BND is not None
        s_BD = gather_cameras(feats.shared_BND, pick.shared_B)
        p_BD = gather_cameras(feats.private_BND, pick.private_B)
        return torch.cat([s_BD, p_BD], dim=-1)

    def decoder_inputs(self, feats: Features, pick: CameraPick) -> Tensor:
        # Reference code: camera n is reconstructed from (s^{c_i}, p^{c_n}); i is the sample's
        # shared camera of this update.
        assert feats.shared_BND is not None and feats.private_BND is not None
        B, N, D = feats.private_BND.shape
        s_BD = gather_cameras(feats.shared_BND, pick.shared_B)
        return torch.cat([s_BD.unsqueeze(1).expand(B, N, D), feats.private_BND], dim=-1)

    def represent(
        self,
        nets: nn.ModuleDict,
        images: Mapping[int, Tensor],
        generator: torch.Generator,
        *,
        deterministic: bool = False,
    ) -> Tensor:
        avail = sorted(images)
        first = images[avail[0]]
        pick = draw_cameras(1, avail, generator, first.device)
        i, j = int(pick.shared_B[0]), int(pick.private_B[0])
        return torch.cat([nets["shared"](images[i]), nets["private"](images[j])], dim=-1)


class SharedOnly(Representation):
    """mvd_shared_only / single: one encoder of `shared_only_dim` (default 2 * feature_dim);
    z = s^{c_i}. With an own actor head (single by default, as the official baseline and
    SAC-AE) the actor reads tanh(LayerNorm(W h)) of the encoder's detached conv map h."""

    def __init__(self, cfg: AgentConfig, spec: ObsSpec) -> None:
        super().__init__(cfg, spec)
        self.width = cfg.shared_only_dim or 2 * cfg.feature_dim
        self.z_dim = self.width
        self.decoder_in_dim = self.width
        self.own_actor_head = cfg.actor_head == "own" or (
            cfg.actor_head == "auto" and cfg.method == "single"
        )

    def build(self, *, channels_last: bool = False) -> nn.ModuleDict:
        enc = self._encoder(self.width, channels_last)
        nets: dict[str, nn.Module] = {"shared": enc}
        if self.own_actor_head:
            nets["actor_head"] = FeatureHead(enc, self.width)
        return nn.ModuleDict(nets)

    def encode(
        self,
        nets: nn.ModuleDict,
        obs_BNCHW: Tensor,
        *,
        shared: bool = True,
        private: bool = True,
        noise: torch.Generator | None = None,
        actor: bool = True,
    ) -> Features:
        if not shared:
            return Features(None)
        if not (self.own_actor_head and actor):
            return Features(_encode_cameras(nets["shared"], obs_BNCHW))
        B, N = obs_BNCHW.shape[:2]
        enc = nets["shared"]
        assert isinstance(enc, Encoder)
        h = enc.conv_features(obs_BNCHW.reshape(B * N, *obs_BNCHW.shape[2:]))
        s = enc.project(h).view(B, N, -1)
        a = nets["actor_head"](h.detach()).view(B, N, -1)
        return Features(s, actor_BND=a)

    def compose(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        assert feats.shared_BND is not None
        return gather_cameras(feats.shared_BND, pick.shared_B)

    def compose_actor(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        if not self.own_actor_head:
            return super().compose_actor(nets, feats, pick)
        assert feats.actor_BND is not None, "encode(..., actor=True) computes the actor's head"
        return gather_cameras(feats.actor_BND, pick.shared_B)

    def decoder_inputs(self, feats: Features, pick: CameraPick) -> Tensor:
        # Without a private part camera n is reconstructed from its own s^{c_n}: a foreign
        # camera's (aligned) shared vector cannot hold what only camera n sees.
        assert feats.shared_BND is not None
        return feats.shared_BND

    def represent(
        self,
        nets: nn.ModuleDict,
        images: Mapping[int, Tensor],
        generator: torch.Generator,
        *,
        deterministic: bool = False,
    ) -> Tensor:
        avail = sorted(images)
        pick = draw_cameras(1, avail, generator, images[avail[0]].device)
        image = images[int(pick.shared_B[0])]
        if self.own_actor_head:  # the actor's own head on the encoder's conv map
            enc = nets["shared"]
            assert isinstance(enc, Encoder)
            head: Tensor = nets["actor_head"](enc.conv_features(image))
            return head
        result: Tensor = nets["shared"](image)
        return result


def bottleneck_cameras(cameras: Sequence[str]) -> list[int]:
    """VIB's third-person cameras: all not named 'first_person' (all but the first if none is)."""
    if "first_person" in cameras:
        return [k for k, c in enumerate(cameras) if c != "first_person"]
    return list(range(1, len(cameras)))


class VIBConcat(Representation):
    """vib: an encoder per camera, a Gaussian bottleneck on the third-person ones, z their
    concatenation (Hsu et al. 2022)."""

    def __init__(self, cfg: AgentConfig, spec: ObsSpec) -> None:
        super().__init__(cfg, spec)
        d = cfg.feature_dim
        self.z_dim = self.num_cameras * d
        self.decoder_in_dim = d
        self.bottlenecked = bottleneck_cameras(spec.cameras)
        self.with_decoder = cfg.base == "sac_ae"

    def build(self, *, channels_last: bool = False) -> nn.ModuleDict:
        d = self.cfg.feature_dim
        nets: dict[str, nn.Module] = {}
        for n in range(self.num_cameras):
            if n in self.bottlenecked:
                nets[f"view{n}"] = enc = self._encoder(2 * d, channels_last)  # (mu, log_std)
                if self.with_decoder:
                    nets[f"recon{n}"] = FeatureHead(enc, d)
            else:
                nets[f"view{n}"] = self._encoder(d, channels_last)
        return nn.ModuleDict(nets)

    def _view(
        self, nets: nn.ModuleDict, n: int, obs_BCHW: Tensor, noise: torch.Generator | None
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """Camera n's slot of z, its (mu, log_std) if bottlenecked, its decoder features."""
        enc = nets[f"view{n}"]
        assert isinstance(enc, Encoder)
        h = enc.conv_features(obs_BCHW)
        out = enc.project(h)
        if n not in self.bottlenecked:
            return out, None, None, (out if self.with_decoder else None)
        mu, log_std = out.chunk(2, dim=-1)
        slot = mu
        if noise is not None:
            eps = torch.randn(mu.shape, generator=noise, device=mu.device, dtype=mu.dtype)
            slot = mu + log_std.exp() * eps
        recon = nets[f"recon{n}"](h) if self.with_decoder else None
        return slot, mu, log_std, recon

    def encode(
        self,
        nets: nn.ModuleDict,
        obs_BNCHW: Tensor,
        *,
        shared: bool = True,
        private: bool = True,
        noise: torch.Generator | None = None,
        actor: bool = True,
    ) -> Features:
        views = [self._view(nets, n, obs_BNCHW[:, n], noise) for n in range(self.num_cameras)]
        K = self.bottlenecked
        recon = [v[3] for v in views]
        return Features(
            torch.stack([v[0] for v in views], dim=1),
            None,
            torch.stack([cast(Tensor, views[n][1]) for n in K], dim=1),
            torch.stack([cast(Tensor, views[n][2]) for n in K], dim=1),
            None if recon[0] is None else torch.stack(cast(list[Tensor], recon), dim=1),
        )

    def compose(self, nets: nn.ModuleDict, feats: Features, pick: CameraPick) -> Tensor:
        assert feats.shared_BND is not None
        return feats.shared_BND.flatten(1)

    def decoder_inputs(self, feats: Features, pick: CameraPick) -> Tensor:
        assert feats.recon_BND is not None, "VIB builds decoder features for SAC-AE only"
        return feats.recon_BND

    def represent(
        self,
        nets: nn.ModuleDict,
        images: Mapping[int, Tensor],
        generator: torch.Generator,
        *,
        deterministic: bool = False,
    ) -> Tensor:
        first = next(iter(images.values()))
        slots = [
            self._view(nets, n, images[n], None if deterministic else generator)[0]
            if n in images
            else first.new_zeros(1, self.cfg.feature_dim, dtype=torch.float32)
            for n in range(self.num_cameras)
        ]  # an absent camera contributes zeros
        return torch.cat(slots, dim=-1)


def make_representation(cfg: AgentConfig, spec: ObsSpec) -> Representation:
    """The representation strategy of `cfg.method`."""
    if cfg.method in ("mvd", "randomised"):
        return SharedPrivate(cfg, spec)
    if cfg.method in ("mvd_shared_only", "single"):
        return SharedOnly(cfg, spec)
    if cfg.method == "vib":
        return VIBConcat(cfg, spec)
    raise ValueError(f"agent.method={cfg.method!r} has no representation")


__all__ = [
    "Features",
    "Representation",
    "SharedOnly",
    "SharedPrivate",
    "VIBConcat",
    "bottleneck_cameras",
    "make_representation",
]
