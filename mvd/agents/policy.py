"""The acting side: z from whichever cameras are available, then the actor.

The design in full: docs/design/mvd.agents.policy.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from mvd.agents.representation import Representation, make_representation
from mvd.agents.seeding import derive_seeds
from mvd.config import AgentConfig
from mvd.nets import Actor, init_weights
from mvd.types import ObsSpec

Obs = Mapping[str, np.ndarray]


def build_actor(cfg: AgentConfig, spec: ObsSpec, rep: Representation) -> Actor:
    return Actor(
        rep.z_dim + spec.proprio_dim,
        spec.action_dim,
        cfg.hidden_dim,
        cfg.actor_log_std_min,
        cfg.actor_log_std_max,
    )


def policy_tensors(encoders: nn.Module, actor: nn.Module) -> dict[str, Tensor]:
    """The broadcast weights: encoders.* and actor.*, float32 CPU copies."""
    out: dict[str, Tensor] = {}
    for prefix, mod in (("encoders", encoders), ("actor", actor)):
        for k, v in mod.state_dict().items():
            out[f"{prefix}.{k}"] = v.detach().to("cpu", torch.float32, copy=True)
    return out


def select_cameras(spec: ObsSpec, obs: Obs, cameras: Sequence[str] | None) -> list[int]:
    """Indices (in spec order) of the cameras to act from: `cameras`, or every one in `obs`."""
    names = [c for c in spec.cameras if c in obs] if cameras is None else list(cameras)
    if not names:
        raise ValueError(f"no training camera in obs (keys {sorted(obs)}; cameras {spec.cameras})")
    unknown = [c for c in names if c not in spec.cameras]
    if unknown:
        raise ValueError(f"unknown camera(s) {unknown}; training cameras {spec.cameras}")
    missing = [c for c in names if c not in obs]
    if missing:
        raise ValueError(f"camera(s) {missing} requested but not in obs (keys {sorted(obs)})")
    return sorted({spec.cameras.index(c) for c in names})


def _image(spec: ObsSpec, name: str, x: np.ndarray | Tensor, device: torch.device) -> Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x)
    if t.dim() == 3:
        t = t.unsqueeze(0)
    if tuple(t.shape) != (1, *spec.image_shape) or t.dtype != torch.uint8:
        raise ValueError(
            f"obs[{name!r}] must be uint8 {spec.image_shape} (or (1, ...)), got "
            f"{t.dtype} {tuple(t.shape)}"
        )
    return t.to(device)


@torch.no_grad()
def representation_of(
    rep: Representation,
    encoders: nn.ModuleDict,
    spec: ObsSpec,
    obs: Obs,
    *,
    cameras: Sequence[str] | None,
    generator: torch.Generator,
    device: torch.device,
    deterministic: bool = False,
) -> Tensor:
    """z (1, z_dim) from the selected cameras (fp32); `deterministic`: no sampled noise in z."""
    idx = select_cameras(spec, obs, cameras)
    images = {n: _image(spec, spec.cameras[n], obs[spec.cameras[n]], device) for n in idx}
    return rep.represent(encoders, images, generator, deterministic=deterministic)


@torch.no_grad()
def act_with(
    rep: Representation,
    encoders: nn.ModuleDict,
    actor: Actor,
    spec: ObsSpec,
    obs: Obs,
    proprio: np.ndarray | None,
    *,
    cameras: Sequence[str] | None,
    deterministic: bool,
    generator: torch.Generator,
    device: torch.device,
) -> np.ndarray:
    """One action (action_dim,) float32 in [-1, 1] for one observation."""
    z = representation_of(
        rep,
        encoders,
        spec,
        obs,
        cameras=cameras,
        generator=generator,
        device=device,
        deterministic=deterministic,
    )
    if spec.proprio_dim:
        if proprio is None:
            raise ValueError(f"this policy needs proprio ({spec.proprio_dim},)")
        p = torch.as_tensor(np.asarray(proprio, dtype=np.float32), device=device).view(1, -1)
        if p.shape[1] != spec.proprio_dim:
            raise ValueError(f"proprio must be ({spec.proprio_dim},), got {tuple(p.shape[1:])}")
        z = torch.cat([z, p], dim=-1)
    out = actor.sample(z, generator, deterministic=deterministic)
    action: np.ndarray = out.action_BA[0].to("cpu", torch.float32).numpy()
    return action


class Policy:
    """Encoders + actor for acting, loaded from the learner's broadcast tensors."""

    def __init__(
        self, cfg: AgentConfig, spec: ObsSpec, *, seed: int, device: str | torch.device = "cpu"
    ) -> None:
        self.cfg = cfg
        self.spec = spec
        self.device = torch.device(device)
        self.rep = make_representation(cfg, spec)
        seeds = derive_seeds(seed)
        init = torch.Generator().manual_seed(seeds.init)
        with torch.random.fork_rng(devices=[]):  # module constructors draw from the global RNG
            self.encoders = self.rep.build()
            init_weights(self.encoders, init)
            self.actor = build_actor(cfg, spec, self.rep)
            init_weights(self.actor, init)
        self.encoders.to(self.device).requires_grad_(False)
        self.actor.to(self.device).requires_grad_(False)
        self.generator = torch.Generator(self.device).manual_seed(seeds.act)

    def tensors(self) -> dict[str, Tensor]:
        return policy_tensors(self.encoders, self.actor)

    def load_tensors(self, tensors: Mapping[str, np.ndarray | Tensor]) -> None:
        """Load `Agent.policy_tensors()` (tensors or numpy arrays); keys and shapes must match,
        dtypes be floating point. Raises ValueError, before changing anything, when they do not.

        Read-only arrays (as decoded from the wire) are fine: they are only read from.
        """
        shapes = {
            f"{prefix}.{k}": tuple(v.shape)
            for prefix, mod in (("encoders", self.encoders), ("actor", self.actor))
            for k, v in mod.state_dict().items()
        }
        if set(tensors) != set(shapes):
            extra, lack = sorted(set(tensors) - set(shapes)), sorted(set(shapes) - set(tensors))
            raise ValueError(f"policy tensors mismatch: unexpected {extra}, missing {lack}")
        parts: dict[str, dict[str, Tensor]] = {"encoders": {}, "actor": {}}
        with warnings.catch_warnings():
            # torch warns that a non-writable array gives a non-writable tensor: we only read.
            warnings.simplefilter("ignore", UserWarning)
            for name, value in tensors.items():
                try:
                    t = torch.as_tensor(value)
                except (TypeError, RuntimeError) as e:  # a dtype torch has no tensor for
                    raise ValueError(f"{name}: {e}") from None
                if not t.is_floating_point():
                    raise ValueError(f"{name}: dtype {t.dtype}, expected floating point")
                if tuple(t.shape) != shapes[name]:
                    raise ValueError(f"{name}: shape {tuple(t.shape)} != {shapes[name]}")
                prefix, key = name.split(".", 1)
                parts[prefix][key] = t
        self.encoders.load_state_dict(parts["encoders"])  # copies into the modules' tensors
        self.actor.load_state_dict(parts["actor"])

    def act(
        self,
        obs: Obs,
        proprio: np.ndarray | None = None,
        *,
        cameras: Sequence[str] | None = None,
        deterministic: bool = False,
    ) -> np.ndarray:
        return act_with(
            self.rep,
            self.encoders,
            self.actor,
            self.spec,
            obs,
            proprio,
            cameras=cameras,
            deterministic=deterministic,
            generator=self.generator,
            device=self.device,
        )

    def representation(
        self, obs: Obs, *, cameras: Sequence[str] | None = None, deterministic: bool = False
    ) -> Tensor:
        """z (z_dim,) as the actor would see it (for tests and saliency)."""
        z = representation_of(
            self.rep,
            self.encoders,
            self.spec,
            obs,
            cameras=cameras,
            generator=self.generator,
            device=self.device,
            deterministic=deterministic,
        )
        return z[0]


__all__ = ["Obs", "Policy", "act_with", "build_actor", "policy_tensors", "representation_of"]
