"""`ZenohTransport`: the `Transport` over an Eclipse Zenoh session, and its config builder.

The design in full: docs/design/protocol.zenoh_transport.md.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh

from protocol.keys import check_key_expr, congestion_for
from protocol.transport import (
    DEFAULT_MAXSIZE,
    Congestion,
    Handle,
    LivelinessCallback,
    QueryHandler,
    Sample,
    Subscription,
    Transport,
    _call_handler,
)

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
_ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws")


@dataclass(frozen=True)
class ZenohSettings:
    """Where a session listens and connects. Endpoints look like "tcp/127.0.0.1:7447"."""

    mode: Mode | None = None
    """peer | client | router; None: the config file's mode, else peer."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (replace the config file's when non-empty)."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (replace the config file's when non-empty)."""
    config_file: str | None = None
    """A Zenoh json5 config (TLS, auth, ...) to start from; its scouting is forced off."""
    lease_ms: int | None = None
    """`transport/link/tx/lease`: how soon a frozen peer is declared dead (Zenoh: 10 s)."""
    reconnect_max_ms: int | None = None
    """`connect/retry`: a lost link is retried after 1 s, doubling up to this (Zenoh: 4 s)."""
    close_timeout_s: float = 5.0
    """`close()` gives up waiting for Zenoh after this long."""
    overrides: tuple[tuple[str, str], ...] = field(default=(), repr=False)
    """(config path, json5 value) pairs inserted last: credentials and access control
    (`protocol.access.client_overrides` / `router_overrides`). Not in repr (passwords)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "overrides", tuple((str(k), str(v)) for k, v in self.overrides))
        if self.mode is not None and self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode {self.mode!r} is not one of peer, client, router")
        for what in ("listen", "connect"):
            for ep in getattr(self, what):
                proto, _, addr = ep.partition("/") if isinstance(ep, str) else ("", "", "")
                if proto not in _ENDPOINT_PROTOCOLS or not addr:
                    raise ValueError(
                        f"{what} endpoint {ep!r} is not <protocol>/<address> with protocol in "
                        f"{', '.join(_ENDPOINT_PROTOCOLS)} (e.g. 'tcp/127.0.0.1:7447')"
                    )
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("mode 'client' needs connect endpoints (scouting is off)")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"config_file {self.config_file!r} does not exist")
        if self.lease_ms is not None and (isinstance(self.lease_ms, bool) or self.lease_ms < 100):
            raise ValueError(f"lease_ms must be an int >= 100, got {self.lease_ms!r}")
        if self.reconnect_max_ms is not None and (
            isinstance(self.reconnect_max_ms, bool) or self.reconnect_max_ms < 1000
        ):
            raise ValueError(
                f"reconnect_max_ms must be an int >= 1000, got {self.reconnect_max_ms!r}"
            )
        if self.close_timeout_s <= 0:
            raise ValueError(f"close_timeout_s must be > 0, got {self.close_timeout_s}")


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The session config of `settings`.

    Multicast and gossip scouting are set off *always*, overriding the config file if it says
    otherwise: discovery must never reach beyond the explicit endpoints (a test checks it).
    """
    config = (
        zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    )
    mode = settings.mode or (None if settings.config_file else "peer")
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.lease_ms is not None:
        config.insert_json5("transport/link/tx/lease", json.dumps(int(settings.lease_ms)))
    if settings.reconnect_max_ms is not None:
        retry = {
            "period_init_ms": 1000,
            "period_max_ms": int(settings.reconnect_max_ms),
            "period_increase_factor": 2,
        }
        config.insert_json5("connect/retry", json.dumps(retry))
    for path, value in settings.overrides:
        config.insert_json5(path, value)
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    return config


def _congestion(c: Congestion) -> zenoh.CongestionControl:
    if c == "block":
        return zenoh.CongestionControl.BLOCK
    if c == "drop":
        return zenoh.CongestionControl.DROP
    raise ValueError(f"congestion {c!r} is not 'block' or 'drop'")


class ZenohTransport(Transport):
    """`Transport` over one Zenoh session (opened here, closed by `close()`).

    Publishers are declared once per (key, congestion) and cached. Subscriber callbacks only
    copy the payload into the subscription's bounded queue. `close()` returns within
    `settings.close_timeout_s` even if Zenoh does not.
    """

    def __init__(self, settings: ZenohSettings | None = None) -> None:
        self.settings = settings or ZenohSettings()
        try:
            self._session = zenoh.open(zenoh_config(self.settings))
        except zenoh.ZError as e:  # a busy listen port, an unreachable router (client mode)...
            s = self.settings
            raise RuntimeError(
                f"cannot open a zenoh {s.mode or 'peer'} session (listen {list(s.listen)}, "
                f"connect {list(s.connect)}, config {s.config_file}): {e}"
            ) from e
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, Congestion], Any] = {}
        self._handles: list[Handle | Subscription] = []
        self._closed = False

    @property
    def session(self) -> zenoh.Session:
        """The underlying session, for what the interface does not cover."""
        return self._session

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    def _publisher(self, key: str, congestion: Congestion) -> Any:
        with self._lock:
            pub = self._publishers.get((key, congestion))
            if pub is None:
                check_key_expr(key)
                pub = self._session.declare_publisher(
                    key, congestion_control=_congestion(congestion)
                )
                self._publishers[(key, congestion)] = pub
            return pub

    def publish(self, key: str, payload: bytes, *, congestion: Congestion | None = None) -> None:
        self._check_open()
        self._publisher(key, congestion or congestion_for(key)).put(payload)

    def subscribe(
        self, key_expr: str, *, maxsize: int = DEFAULT_MAXSIZE, newest_wins: bool = False
    ) -> Subscription:
        self._check_open()
        sub = Subscription(check_key_expr(key_expr), maxsize, newest_wins=newest_wins)

        def on_sample(s: zenoh.Sample) -> None:  # on a Zenoh thread: copy and queue only
            sub.push(Sample(str(s.key_expr), s.payload.to_bytes()))

        zsub = self._session.declare_subscriber(key_expr, on_sample)
        sub.add_close_callback(zsub.undeclare)
        self._track(sub)
        return sub

    def declare_queryable(self, key: str, handler: QueryHandler) -> Handle:
        self._check_open()
        check_key_expr(key)

        def on_query(q: zenoh.Query) -> None:
            request = q.payload.to_bytes() if q.payload is not None else b""
            reply = _call_handler(handler, key, request)
            if reply is not None:
                q.reply(key, reply)

        qbl = self._session.declare_queryable(key, on_query)
        return self._track(Handle(qbl.undeclare))

    def get(self, key: str, payload: bytes = b"", *, timeout: float = 5.0) -> bytes | None:
        self._check_open()
        check_key_expr(key)
        replies = self._session.get(key, payload=payload or None, timeout=timeout)
        for r in replies:  # blocks until a reply, the end of the query, or the timeout
            if r.ok is not None:
                return r.ok.payload.to_bytes()
            log.warning("query %s answered with an error: %r", key, r.err)
        return None

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        token = self._session.liveliness().declare_token(check_key_expr(key))
        return self._track(Handle(token.undeclare))

    def watch_liveliness(self, key_expr: str, on_change: LivelinessCallback) -> Handle:
        self._check_open()
        check_key_expr(key_expr)

        def on_sample(s: zenoh.Sample) -> None:
            try:
                on_change(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback for %s failed", s.key_expr)

        zsub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._track(Handle(zsub.undeclare))

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        self._check_open()
        pub = self._publisher(key, "block")
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def _track(self, h: Any) -> Any:
        with self._lock:
            self._handles.append(h)
        return h

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
            publishers, self._publishers = list(self._publishers.values()), {}

        def shutdown() -> None:
            for h in reversed(handles):
                h.close()
            for p in publishers:
                p.undeclare()
            self._session.close()

        worker = threading.Thread(target=_log_errors(shutdown), name="zenoh-close", daemon=True)
        worker.start()
        worker.join(self.settings.close_timeout_s)
        if worker.is_alive():
            log.warning("zenoh session did not close within %.1f s", self.settings.close_timeout_s)

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _log_errors(fn: Any) -> Any:
    def run() -> None:
        try:
            fn()
        except Exception:
            log.warning("error while closing the zenoh session", exc_info=True)

    return run
