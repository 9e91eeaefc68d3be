"""Samples-per-insert rate limiting (Reverb's idea), so that a 2-core machine trains at the
paper's update-to-data ratio whichever side is faster.

The design in full: docs/design/learner.rate_limiter.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class RateLimiter:
    ratio: float
    """Updates per env step after init_steps."""
    init_steps: int
    max_ahead: int
    learner_wait_s: float = 0.0
    """Seconds the learner spent waiting for data (cumulative)."""
    learner_waits: int = 0

    def target_updates(self, env_steps: int) -> int:
        """How many updates the data so far allows in all."""
        if env_steps < self.init_steps:
            return 0
        return math.floor(self.ratio * (env_steps - self.init_steps) + 1e-9)

    def may_update(self, env_steps: int, updates: int) -> bool:
        return updates < self.target_updates(env_steps)

    def allowed_env_steps(self, updates: int) -> int:
        """Actors pause once the run's env steps reach this."""
        return self.init_steps + math.ceil(updates / self.ratio) + self.max_ahead

    def note_wait(self, seconds: float) -> None:
        self.learner_wait_s += seconds
        self.learner_waits += 1

    def utd(self, env_steps: int, updates: int) -> float:
        """Achieved updates per env step since init_steps (0 before)."""
        trained_on = env_steps - self.init_steps
        return updates / trained_on if trained_on > 0 else 0.0

    def state_dict(self) -> dict[str, float | int]:
        return {"learner_wait_s": self.learner_wait_s, "learner_waits": self.learner_waits}

    def load_state_dict(self, state: dict[str, float | int]) -> None:
        self.learner_wait_s = float(state["learner_wait_s"])
        self.learner_waits = int(state["learner_waits"])
