"""The `Transport` interface, its bounded subscription queue, and the in-process implementation.

The design in full: docs/design/protocol.transport.md.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

from protocol.keys import check_key_expr, key_intersects

log = logging.getLogger(__name__)

Congestion = Literal["block", "drop"]
"""`block`: wait for room (weights, transitions: Zenoh's DROP silently loses big fragmented
messages); `drop`: drop under congestion (telemetry where only the latest matters)."""
QueryHandler = Callable[[bytes], bytes | None]
"""Request payload -> reply payload (None: no reply)."""
LivelinessCallback = Callable[[str, bool], None]
"""(token key, alive) on every appearance and disappearance."""
DEFAULT_MAXSIZE = 1024


@dataclass(frozen=True, slots=True)
class Sample:
    """One received payload and the key it was published on."""

    key: str
    payload: bytes


class Handle:
    """Something declared (a queryable, a token, a watcher); `close()` undeclares it, once."""

    def __init__(self, close: Callable[[], None]) -> None:
        self._close: Callable[[], None] | None = close
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            close, self._close = self._close, None
        if close is not None:
            close()

    @property
    def closed(self) -> bool:
        return self._close is None


class Subscription:
    """A bounded FIFO of received samples; on overflow the oldest is dropped and counted.
    `newest_wins`: the reader wants the newest sample only (weights, progress), so what a
    newer one pushes out is superseded, not lost (`protocol.receive` counts it apart from drops).
    """

    def __init__(
        self, key_expr: str, maxsize: int = DEFAULT_MAXSIZE, *, newest_wins: bool = False
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.key_expr = key_expr
        self.maxsize = maxsize
        self.newest_wins = newest_wins
        self._queue: collections.deque[Sample] = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._received = 0
        self._dropped = 0
        self._closed = False
        self._on_close: list[Callable[[], None]] = []

    @property
    def received(self) -> int:
        """Samples that arrived (including those later dropped by overflow)."""
        return self._received

    @property
    def dropped_overflow(self) -> int:
        """Samples dropped because the queue was full (the oldest go first)."""
        return self._dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return len(self._queue)

    def push(self, sample: Sample) -> None:
        """Called by the transport (any thread); never blocks for long."""
        with self._cond:
            if self._closed:
                return
            self._received += 1
            if len(self._queue) >= self.maxsize:
                self._queue.popleft()
                self._dropped += 1
            self._queue.append(sample)
            self._cond.notify()

    def get(self, timeout: float | None = 0.0) -> Sample | None:
        """The oldest sample, waiting up to `timeout` s (0: don't wait; None: forever)."""
        with self._cond:
            if not self._queue and timeout != 0.0:
                self._cond.wait_for(lambda: bool(self._queue) or self._closed, timeout)
            return self._queue.popleft() if self._queue else None

    def drain(self, max_items: int | None = None) -> list[Sample]:
        """Up to `max_items` (None: all) queued samples, oldest first, without waiting."""
        with self._cond:
            n = len(self._queue) if max_items is None else min(max_items, len(self._queue))
            return [self._queue.popleft() for _ in range(n)]

    def add_close_callback(self, fn: Callable[[], None]) -> None:
        self._on_close.append(fn)

    def close(self) -> None:
        """Stop receiving (undeclares the subscriber); queued samples can still be drained."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        for fn in self._on_close:
            try:
                fn()
            except Exception:  # undeclaring on a closing session may fail: nothing to do
                log.debug("closing subscription %s", self.key_expr, exc_info=True)


class Transport(Protocol):
    """Publish/subscribe, query and liveliness over some bus (see the module docstring)."""

    def publish(self, key: str, payload: bytes, *, congestion: Congestion | None = None) -> None:
        """Put `payload` on `key` (a concrete key, no wildcards), with the congestion control
        `keys.wiring()` gives the key unless `congestion` says otherwise."""
        ...

    def subscribe(
        self, key_expr: str, *, maxsize: int = DEFAULT_MAXSIZE, newest_wins: bool = False
    ) -> Subscription:
        """Receive every put matching `key_expr` into a bounded queue (`Subscription`)."""
        ...

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        """Answer `get`s on `key` with `handler(request payload)` (None: no answer)."""
        ...

    def get(self, key: str, payload: bytes = b"", *, timeout: float = 5.0) -> bytes | None:
        """Query `key`: the first reply's payload, or None when nobody answered in `timeout`."""
        ...

    def declare_token(self, key: str) -> Handle:
        """A liveliness token: alive until closed or until this process dies."""
        ...

    def watch_liveliness(self, key_expr: str, on_change: LivelinessCallback) -> Handle:
        """Call `on_change(key, alive)` for tokens matching `key_expr`, existing ones first."""
        ...

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        """Wait until some subscriber matches `key` (so a first put is not lost)."""
        ...

    def close(self) -> None:
        """Undeclare everything and leave the bus, within a bounded time."""
        ...

    def serve_latest(self, key: str, get_payload: Callable[[], bytes | None]) -> Handle:
        """Serve `get_payload()` (e.g. the newest encoded `Weights`) to every `get` on `key`."""
        return self.declare_queryable(key, lambda _request: get_payload())


def _call_handler(handler: QueryHandler, key: str, request: bytes) -> bytes | None:
    try:
        return handler(request)
    except Exception:  # a failing handler must not take the transport thread down
        log.exception("queryable handler for %s failed", key)
        return None


class InProcessBus:
    """The shared medium of several `InProcessTransport`s in one process."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subscriptions: list[Subscription] = []
        self.queryables: list[tuple[str, QueryHandler]] = []
        self.tokens: collections.Counter[str] = collections.Counter()
        self.watchers: list[tuple[str, LivelinessCallback]] = []

    def notify_liveliness(self, key: str, alive: bool) -> None:
        with self.lock:
            watchers = [fn for expr, fn in self.watchers if key_intersects(expr, key)]
        for fn in watchers:
            try:
                fn(key, alive)
            except Exception:
                log.exception("liveliness callback for %s failed", key)


class InProcessTransport(Transport):
    """`Transport` within one process: a shared `InProcessBus` instead of a network.

    Payloads are passed as the same immutable bytes objects. Puts are delivered synchronously
    (into the subscribers' queues), queries answered on the caller's thread.
    """

    def __init__(self, bus: InProcessBus | None = None) -> None:
        self.bus = bus if bus is not None else InProcessBus()
        self._handles: list[Handle | Subscription] = []
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    def publish(self, key: str, payload: bytes, *, congestion: Congestion | None = None) -> None:
        self._check_open()
        check_key_expr(key)
        sample = Sample(key, bytes(payload))
        with self.bus.lock:
            subs = [s for s in self.bus.subscriptions if key_intersects(s.key_expr, key)]
        for s in subs:
            s.push(sample)

    def subscribe(
        self, key_expr: str, *, maxsize: int = DEFAULT_MAXSIZE, newest_wins: bool = False
    ) -> Subscription:
        self._check_open()
        sub = Subscription(check_key_expr(key_expr), maxsize, newest_wins=newest_wins)

        def remove() -> None:
            with self.bus.lock:
                self.bus.subscriptions.remove(sub)

        sub.add_close_callback(remove)
        with self.bus.lock:
            self.bus.subscriptions.append(sub)
        self._handles.append(sub)
        return sub

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        entry = (check_key_expr(key), handler)
        with self.bus.lock:
            self.bus.queryables.append(entry)

        def remove() -> None:
            with self.bus.lock:
                self.bus.queryables.remove(entry)

        return self._track(Handle(remove))

    def get(self, key: str, payload: bytes = b"", *, timeout: float = 5.0) -> bytes | None:
        self._check_open()
        check_key_expr(key)
        with self.bus.lock:
            handlers = [h for k, h in self.bus.queryables if key_intersects(k, key)]
        for h in handlers:
            reply = _call_handler(h, key, bytes(payload))
            if reply is not None:
                return bytes(reply)
        return None

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        check_key_expr(key)
        with self.bus.lock:
            self.bus.tokens[key] += 1
            first = self.bus.tokens[key] == 1
        if first:
            self.bus.notify_liveliness(key, True)

        def remove() -> None:
            with self.bus.lock:
                self.bus.tokens[key] -= 1
                last = self.bus.tokens[key] == 0
                if last:
                    del self.bus.tokens[key]
            if last:
                self.bus.notify_liveliness(key, False)

        return self._track(Handle(remove))

    def watch_liveliness(self, key_expr: str, on_change: LivelinessCallback) -> Handle:
        self._check_open()
        entry = (check_key_expr(key_expr), on_change)
        with self.bus.lock:
            self.bus.watchers.append(entry)
            existing = [k for k in self.bus.tokens if key_intersects(key_expr, k)]
        for k in existing:  # history=True, as with Zenoh
            on_change(k, True)

        def remove() -> None:
            with self.bus.lock:
                self.bus.watchers.remove(entry)

        return self._track(Handle(remove))

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            with self.bus.lock:
                if any(key_intersects(s.key_expr, key) for s in self.bus.subscriptions):
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def _track(self, h: Handle) -> Handle:
        self._handles.append(h)
        return h

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()

    def __enter__(self) -> InProcessTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
