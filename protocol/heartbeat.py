"""A process's liveliness token and heartbeats, the same for every role.

beats = Heartbeats(transport, run, "actor", "actor0")   # declares mvd/<run>/alive/actor/actor0
beats.beat("running", {"env_steps": 120})                # at most one a second
beats.beat("stopped", counters, force=True)              # the last one, on exit
beats.close()                                            # the token goes: watchers see it
"""

from __future__ import annotations

import os
import time

from protocol import keys
from protocol.codec import encode
from protocol.messages import Heartbeat
from protocol.transport import Transport

HEARTBEAT_EVERY_S = 1.0


class Heartbeats:
    """Declares the process's liveliness token at once and publishes `Heartbeat`s on demand,
    at most one per `every_s` unless forced."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        role: str,
        process_id: str,
        *,
        every_s: float = HEARTBEAT_EVERY_S,
    ) -> None:
        self.transport = transport
        self.args = (run, role, process_id)
        self.key = keys.heartbeat_key(run, role, process_id)
        self.token = transport.declare_token(keys.alive_key(run, role, process_id))
        self.every_s = every_s
        self.last = -float("inf")
        self.seq = 0

    def beat(self, status: str, counters: dict[str, int], *, force: bool = False) -> None:
        """Publish a heartbeat unless one went out less than `every_s` ago (`force`: the last
        one, on exit: its counters are the process's final ones)."""
        now = time.monotonic()
        if now - self.last < self.every_s and not force:
            return
        self.last, self.seq = now, self.seq + 1
        run, role, process_id = self.args
        hb = Heartbeat(
            run_id=run, sender=process_id, seq=self.seq, role=role, process_id=process_id,
            pid=os.getpid(), status=status, counters=counters,
        )  # fmt: skip
        self.transport.publish(self.key, encode(hb))

    def close(self) -> None:
        self.token.close()
