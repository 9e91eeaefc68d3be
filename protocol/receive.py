"""Drain a subscription, decode, count, drop: what every receiving loop does.

The design in full: docs/design/protocol.receive.md.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, TypeVar

from protocol import keys
from protocol.codec import DecodeError, Limits, decode
from protocol.transport import Subscription

log = logging.getLogger(__name__)


@dataclass
class ReceiveCounters:
    """What one receiver saw. `dropped` reasons: the `DecodeError` reasons plus "overflow"."""

    received: int = 0
    """Payloads taken from the subscription (not counting those lost to overflow)."""
    decoded: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    superseded: int = 0
    """Samples a newer one pushed out of a `newest_wins` subscription: not drops (a busy
    evaluator skips the weights broadcast while it evaluated and loads the newest)."""
    log_every_s: float = 10.0
    _overflow_seen: dict[int, tuple[Subscription, int]] = field(default_factory=dict, repr=False)
    """Per subscription (by id, the subscription held so the id stays its own): the overflow
    count already added. One counter may serve several subscriptions (a role's weights and
    progress): a single number here multiplied the overflow figure (issue 17)."""
    _last_log: dict[str, tuple[float, int]] = field(default_factory=dict, repr=False)

    def drop(self, reason: str, detail: str = "") -> None:
        """Count one dropped payload; log the reason if it was not logged recently."""
        self.add_drops(reason, 1, detail)

    def add_drops(self, reason: str, n: int, detail: str = "") -> None:
        if n <= 0:
            return
        self.dropped[reason] = total = self.dropped.get(reason, 0) + n
        now = time.monotonic()
        last_t, last_total = self._last_log.get(reason, (-float("inf"), 0))
        if now - last_t >= self.log_every_s:
            log.warning(
                "dropped %d message(s) (%s; %d in all): %s",
                total - last_total,
                reason,
                total,
                detail,
            )
            self._last_log[reason] = (now, total)

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())

    def as_dict(self) -> dict[str, int]:
        """Flat counters for a `Heartbeat` or `Progress.drops`."""
        return {
            "received": self.received,
            "decoded": self.decoded,
            "superseded": self.superseded,
            **{f"dropped_{k}": v for k, v in self.dropped.items()},
        }


_M = TypeVar("_M")


def receive(
    sub: Subscription,
    limits: Limits | None,
    expected_run: str | None,
    counters: ReceiveCounters,
    *,
    expect: type[_M] | tuple[type[_M], ...],
    max_items: int | None = None,
) -> list[_M]:
    """Decode what `sub` holds now (up to `max_items`), count every drop, return the good ones.
    `expect`: the message class this key carries (a tap on several keys: a tuple); another is
    a "wrong_type" drop."""
    _, seen = counters._overflow_seen.get(id(sub), (sub, 0))
    overflow = sub.dropped_overflow
    if sub.newest_wins:
        counters.superseded += overflow - seen
    else:
        counters.add_drops(
            "overflow", overflow - seen, f"subscription {sub.key_expr} full ({sub.maxsize})"
        )
    counters._overflow_seen[id(sub)] = (sub, overflow)
    out: list[Any] = []
    for sample in sub.drain(max_items):
        counters.received += 1
        try:
            msg = decode(sample.payload, limits=limits, expected_run=expected_run, expect=expect)
        except DecodeError as e:
            counters.drop(e.reason, f"on {sample.key}: {e}")
            continue
        wrong = [
            f"{name} {getattr(msg, name)!r}"
            for name, value in keys.fixed_by_key(sample.key).items()
            if getattr(msg, name, value) != value
        ]
        if wrong:  # an actor's chunk that says it is another's would steer that one's stream
            counters.drop("key_mismatch", f"on {sample.key}: {', '.join(wrong)}")
            continue
        counters.decoded += 1
        out.append(msg)
    return out
