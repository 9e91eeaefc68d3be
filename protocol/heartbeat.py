"""A process's liveliness token and heartbeats, the same for every role.

The design in full: docs/design/protocol.heartbeat.md.
"""

from __future__ import annotations

import logging
import os
import threading
import time

from protocol import keys
from protocol.codec import encode
from protocol.messages import Heartbeat
from protocol.transport import Transport

log = logging.getLogger(__name__)

HEARTBEAT_EVERY_S = 1.0


class Heartbeats:
    """Declares the process's liveliness token at once and publishes `Heartbeat`s: on demand, at
    most one per `every_s` unless forced, or from a thread of their own (`background`)."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        role: str,
        process_id: str,
        *,
        every_s: float = HEARTBEAT_EVERY_S,
        background: bool = False,
    ) -> None:
        self.transport = transport
        self.args = (run, role, process_id)
        self.key = keys.heartbeat_key(run, role, process_id)
        self.token = transport.declare_token(keys.alive_key(run, role, process_id))
        self.every_s = every_s
        self.last = -float("inf")
        self.seq = 0
        self._lock = threading.Lock()  # one publisher at a time: seq stays in order
        self._state: tuple[str, dict[str, int]] = ("starting", {})
        self._reported = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background:
            self._thread = threading.Thread(
                target=self._run, name=f"heartbeat-{process_id}", daemon=True
            )
            self._thread.start()

    def beat(self, status: str, counters: dict[str, int], *, force: bool = False) -> None:
        """Report the loop's state. Without a thread: publish it unless a heartbeat went out
        less than `every_s` ago. `force`: publish now (the last one, on exit: its counters are
        the process's final ones)."""
        with self._lock:
            self._state, self._reported = (status, dict(counters)), time.monotonic()
        if force or self._thread is None:
            self._publish(force=force)

    def _publish(self, *, force: bool) -> None:
        with self._lock:
            now = time.monotonic()
            if now - self.last < self.every_s and not force:
                return
            self.last, self.seq = now, self.seq + 1
            status, counters = self._state
            if self._thread is not None:
                counters = {**counters, "loop_s": int(now - self._reported)}
            run, role, process_id = self.args
            hb = Heartbeat(
                run_id=run,
                sender=process_id,
                seq=self.seq,
                role=role,
                process_id=process_id,
                pid=os.getpid(),
                status=status,
                counters=counters,
            )
            self.transport.publish(self.key, encode(hb))

    def _run(self) -> None:
        """The thread: a heartbeat every `every_s` until `close()`; a failed publish (the
        transport closing under it) is logged once and ends the thread."""
        while not self._stop.is_set():
            try:
                self._publish(force=False)
            except Exception:
                if not self._stop.is_set():
                    log.warning("heartbeat thread stopped: publish failed", exc_info=True)
                return
            self._stop.wait(max(0.01, self.last + self.every_s - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.token.close()
