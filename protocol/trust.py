"""Checks of what a role receives against the run, before it is used (issue 17).

The design in full: docs/design/protocol.trust.md.
"""

from __future__ import annotations

from protocol.messages import Progress, Weights
from protocol.receive import ReceiveCounters

LEARNER_SENDER = "learner"
"""The `sender` of every `Weights` and `Progress` (`learner.core.LEARNER_ID`)."""


def learner_message_ok(
    msg: Weights | Progress, counters: ReceiveCounters, *, total_steps: int
) -> bool:
    """Whether weights or progress may be used: sent by the learner ("not_from_learner"
    otherwise), and a `Progress` with `done` only once the run's budget of `total_steps` env
    steps is spent ("implausible_done": a fake `done` made every actor and evaluator exit)."""
    if msg.sender != LEARNER_SENDER:
        counters.drop("not_from_learner", f"{type(msg).__name__} from {msg.sender!r}")
        return False
    if isinstance(msg, Progress) and msg.done and msg.env_steps < total_steps:
        counters.drop(
            "implausible_done",
            f"progress done at {msg.env_steps} env steps, budget {total_steps}",
        )
        return False
    return True
