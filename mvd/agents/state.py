"""All learner state in one object (Acme's TrainingState), saved and restored exactly.

`state_dict()` holds only tensors, plain Python numbers/strings and nested dicts/lists of them
(module and optimiser state dicts, log α, the update counter, the generators' states), so it
round-trips through `torch.save` / `torch.load(weights_only=True)`; a resumed agent's next
update is bitwise the uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from mvd.nets import Actor, Critic, Decoder

STATE_VERSION = 1
TARGETS = {"target_encoders": "encoders", "critic_target": "critic", "key_encoders": "encoders"}
"""EMA modules -> the online module each is a copy of at the start (and after a slim load)."""


@dataclass
class TrainingState:
    encoders: nn.ModuleDict
    """Online representation modules (shared/private encoders, VIB head + fusion)."""
    target_encoders: nn.ModuleDict
    """EMA copies (τ_enc) used by the target critic."""
    critic: Critic
    critic_target: Critic
    actor: Actor
    log_alpha: Tensor
    update_generator: torch.Generator
    """Every random choice of an update: cameras, shifts, actor noise, VIB noise, 5-bit noise."""
    act_generator: torch.Generator
    """Random choices of `act`: the camera pair of a subset and the action noise."""
    optimizers: dict[str, torch.optim.Optimizer] = field(default_factory=dict)
    decoder: Decoder | None = None
    aux: nn.Module | None = None
    """Parameters of the auxiliary loss (the bilinear W), if any."""
    key_encoders: nn.ModuleDict | None = None
    """Reference MVD: EMA key encoders when their rate differs from the target encoders'."""
    step: int = 0
    """Updates done."""

    def modules(self) -> dict[str, nn.Module]:
        mods: dict[str, nn.Module | None] = {
            "encoders": self.encoders,
            "target_encoders": self.target_encoders,
            "key_encoders": self.key_encoders,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor": self.actor,
            "decoder": self.decoder,
            "aux": self.aux,
        }
        return {k: m for k, m in mods.items() if m is not None}

    def state_dict(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "step": self.step,
            "modules": {k: m.state_dict() for k, m in self.modules().items()},
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "rng": {
                "update": self.update_generator.get_state(),
                "act": self.act_generator.get_state(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore exactly; a `slim_state` restores the online modules, log α, the step and the
        generators, with the EMA copies set to the online modules and the optimisers' moments
        fresh."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"training state version {state.get('version')} != {STATE_VERSION}")
        mods = self.modules()
        slim = bool(state.get("slim"))
        if slim:
            mods = {k: m for k, m in mods.items() if k not in TARGETS}
        if set(state["modules"]) != set(mods):
            raise ValueError(f"state has modules {sorted(state['modules'])}, agent {sorted(mods)}")
        if set(state["optimizers"]) != set(self.optimizers):
            have, want = sorted(state["optimizers"]), sorted(self.optimizers)
            raise ValueError(f"state has optimisers {have}, agent {want}")
        for k, m in mods.items():
            m.load_state_dict(state["modules"][k])
        if slim:
            for k, m in self.modules().items():
                if k in TARGETS:
                    m.load_state_dict(mods[TARGETS[k]].state_dict())
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        self.update_generator.set_state(state["rng"]["update"].cpu())
        self.act_generator.set_state(state["rng"]["act"].cpu())
        self.step = int(state["step"])


def slim_state(state: dict[str, Any]) -> dict[str, Any]:
    """`state` (a `TrainingState.state_dict()`) without what a restart can rebuild: the EMA
    modules (`TARGETS`: set to their online module on load) and the optimisers' moments (their
    hyperparameters kept). Under half the bytes (the 32 px MVD agent: 16 MB of 27 MB, and
    Adam's 33 MB): what `experiments/study_carry.py` commits so that a run survives its
    machine. Loading it is not the uninterrupted run: the targets jump to the online networks
    and Adam starts over."""
    opts = {k: {**o, "state": {}} for k, o in state["optimizers"].items()}
    return {
        **state,
        "slim": True,
        "modules": {k: v for k, v in state["modules"].items() if k not in TARGETS},
        "optimizers": opts,
    }


__all__ = ["STATE_VERSION", "TARGETS", "TrainingState", "slim_state"]
