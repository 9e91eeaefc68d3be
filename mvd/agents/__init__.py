"""Agents: SAC-AE and DrQ updates with auxiliary strategies (MVD, SharedOnly, VIB, none).

Public API:
    make_agent(cfg, spec, *, seed) -> Agent
    Agent.update(batch) -> UpdateStats          one gradient update (`agent.py` docstring)
    Agent.act(obs, proprio=None, *, cameras=None, deterministic=False) -> np.ndarray
    Agent.state_dict() / Agent.load_state_dict()  the whole TrainingState, restored exactly
    Agent.policy_tensors() -> dict[str, Tensor]  encoders.* + actor.*, float32 CPU
    Policy(cfg, spec, *, seed): load_tensors, act, representation (actor side, no critic)

Layout: `agent.py` the orchestrator; `base.py` / `sac_ae.py` / `drq.py` the base algorithm;
`aux.py` the auxiliary losses; `representation.py` the encoders and how z is built;
`cameras.py` the camera sampling; `policy.py` acting; `state.py` the checkpointable state;
`stats.py` what an update returns.
"""

from __future__ import annotations

from mvd.agents.agent import Agent
from mvd.agents.policy import Policy
from mvd.agents.state import TrainingState
from mvd.agents.stats import LossTerms, UpdateStats
from mvd.config import AgentConfig
from mvd.types import ObsSpec


def make_agent(cfg: AgentConfig, spec: ObsSpec, *, seed: int) -> Agent:
    """The agent of `cfg` (base x method) for observations shaped like `spec`."""
    return Agent(cfg, spec, seed=seed)


__all__ = ["Agent", "LossTerms", "Policy", "TrainingState", "UpdateStats", "make_agent"]
