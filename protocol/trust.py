"""Checks of what a role receives against the run, before it is used (issue 17).

The codec already checks every message's shape and run id (`decode`); these are the checks that
need the run's facts. Each refusal is counted in a `ReceiveCounters` under its reason and the
message dropped: no role exits because of what it received.

    if learner_message_ok(msg, counters, total_steps=cfg.total_steps):
        role.on_progress(msg)

With access control on (`protocol.access`), Zenoh itself keeps any other session from putting
on the weights and progress keys; these checks hold without it too.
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
