"""Agents: SAC-AE and DrQ updates with auxiliary strategies (MVD, SharedOnly, VIB, none).

The design in full: docs/design/mvd.agents.md.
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
