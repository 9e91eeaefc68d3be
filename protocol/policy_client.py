"""A robot-side client of a policy server (`mvd-cluster serve`): frames in, action out.

The design in full: docs/design/protocol.policy_client.md.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import Codec, DecodeError, decode, encode
from protocol.messages import ActReply, ActRequest
from protocol.transport import Transport
from protocol.zenoh_transport import ZenohSettings, ZenohTransport


class PolicyError(RuntimeError):
    """The policy server could not give an action (see the subclasses)."""


class PolicyTimeoutError(PolicyError, TimeoutError):
    """No policy server answered in time (not running, not reachable, or another run id)."""


class PolicyReplyError(PolicyError):
    """The server answered with an error (a bad request): `reply.error` says what was wrong."""

    def __init__(self, reply: ActReply) -> None:
        super().__init__(f"policy server {reply.sender!r} rejected the request: {reply.error}")
        self.reply = reply


class PolicyClient:
    """Requests actions from the policy server of run `run` (key `keys.policy_act_key(run)`).

    `transport`: a `Transport` to use (not closed by `close()`), or `ZenohSettings` for a
    session opened here and closed by `close()`. Not thread-safe: one client per thread.
    """

    def __init__(
        self,
        transport: Transport | ZenohSettings,
        run: str,
        *,
        sender: str | None = None,
        codec: Codec = "zstd",
    ) -> None:
        self.run = keys.check_name(run, "run id")
        self.key = keys.policy_act_key(self.run)
        self.sender = keys.check_name(sender or f"client-{os.getpid()}", "sender")
        self.codec: Codec = codec
        self._owns = isinstance(transport, ZenohSettings)
        self.transport: Transport = (
            ZenohTransport(transport) if isinstance(transport, ZenohSettings) else transport
        )
        self._seq = 0

    def act(
        self,
        frames: Mapping[str, np.ndarray],
        proprio: Any = None,
        *,
        timeout: float = 1.0,
        deterministic: bool = True,
    ) -> ActReply:
        """The server's `ActReply` for one observation.

        frames: camera -> uint8 (3 * frame_stack, H, W) (ValueError for another dtype or rank);
        proprio: float32 (P,) when the policy uses it. Raises `PolicyTimeoutError` when nobody
        answers within `timeout` s, `PolicyReplyError` when the server rejects the request.
        """
        request = ActRequest(
            run_id=self.run,
            sender=self.sender,
            seq=self._seq,
            frames={c: np.ascontiguousarray(f) for c, f in frames.items()},
            proprio=None if proprio is None else np.asarray(proprio, np.float32).reshape(-1),
            deterministic=deterministic,
        )
        self._seq += 1
        payload = self.transport.get(self.key, encode(request, codec=self.codec), timeout=timeout)
        if payload is None:
            raise PolicyTimeoutError(
                f"no policy server answered on {self.key} within {timeout:g} s (is "
                f"`mvd-cluster serve` running for run {self.run!r} and reachable?)"
            )
        try:
            reply = decode(payload, expected_run=self.run, expect=ActReply)
        except DecodeError as e:
            raise PolicyError(f"unreadable reply from {self.key}: {e}") from None
        if reply.error:
            raise PolicyReplyError(reply)
        return reply

    def wait_for_server(self, timeout: float) -> bool:
        """Wait until a policy server of this run is up (its liveliness token is seen)."""
        seen = threading.Event()

        def on_change(key: str, alive: bool) -> None:
            try:
                role = keys.parse_alive_key(key)[1]
            except ValueError:
                return
            if alive and role == "policy_server":
                seen.set()

        handle = self.transport.watch_liveliness(keys.alive_all_key(self.run), on_change)
        try:
            return seen.wait(timeout)
        finally:
            handle.close()

    def close(self) -> None:
        if self._owns:
            self.transport.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["PolicyClient", "PolicyError", "PolicyReplyError", "PolicyTimeoutError"]
