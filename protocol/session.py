"""Opening a role's Zenoh session from the run's network settings (`open_transport`), with
per-role access control when the run has credentials (`protocol.access`).

`net` is anything shaped like `mvd.config.NetworkConfig` (`NetworkSettings`): protocol does not
import mvd. Bad settings raise `SessionConfigError` (a ValueError naming the field).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from typing import Protocol, cast

import zenoh

from protocol import access as acl
from protocol.keys import Role
from protocol.zenoh_transport import Mode, ZenohSettings, ZenohTransport

ACCESS_ENV = "MVD_ACCESS_DIR"
"""Environment variable naming a run's access folder (`protocol.access`), used by
`open_transport` when no `access=` is given: how a supervisor switches its children on."""


RETRY_S = 0.5
"""How often a client that waits for its router tries again."""


class SessionConfigError(ValueError):
    """Network settings that cannot work (the message names the field)."""


class SessionStoppedError(RuntimeError):
    """The role was stopped (its `stop` event set) while it waited for its router."""


class NetworkSettings(Protocol):
    """What `open_transport` reads of a run's network settings (`mvd.config.NetworkConfig`)."""

    @property
    def learner_mode(self) -> str: ...
    @property
    def mode(self) -> str: ...
    @property
    def listen(self) -> tuple[str, ...]: ...
    @property
    def connect(self) -> tuple[str, ...]: ...
    @property
    def config_file(self) -> str: ...
    @property
    def router_wait_s(self) -> float: ...
    @property
    def lease_ms(self) -> int: ...
    @property
    def reconnect_max_ms(self) -> int: ...


def open_transport(
    net: NetworkSettings,
    role: Role,
    *,
    wait_s: float | None = None,
    access: str | os.PathLike[str] | None = None,
    process_id: str | None = None,
    stop: threading.Event | None = None,
) -> ZenohTransport:
    """A Zenoh session for `role`. The learner listens on `net.listen` in `net.learner_mode`
    (a router by default: Zenoh peers do not forward for each other without scouting, so on
    one machine the learner's session routes between the clients), connecting to
    `net.connect` if given (a real router). In `learner_mode='client'` it does not listen (a
    client needs no listener, and one on `net.listen` would take a router's port on the same
    host). Every other role is a `net.mode` session (client) connected to `net.connect`, else
    to the `net.config_file`'s connect endpoints, else to the learner's listen endpoints.
    Multicast scouting is always off. Raises SessionConfigError for endpoints that cannot work.

    Access control (opt-in): with `access` (a folder written by
    `protocol.access.write_credentials`; default: the `MVD_ACCESS_DIR` environment variable,
    unset = no access control, as before) the session authenticates as `role` (actors as
    `process_id`, e.g. "actor0"), and the learner's router session requires every other
    session to authenticate and applies the per-role rules generated from `keys.wiring()`.

    `stop` (a role's signal event): set while a client waits for its router, the wait ends
    with `SessionStoppedError` (Ctrl-C on an actor started before its learner, or `up` stopping
    children that are still connecting)."""
    if net.config_file and not os.path.isfile(net.config_file):
        raise SessionConfigError(
            f"network.config_file={net.config_file!r} is invalid: no such file (a relative "
            f"path is from the working directory, {os.getcwd()})"
        )
    if role == "learner":
        mode, listen, connect = net.learner_mode, net.listen, net.connect
        if mode == "client":
            listen = ()
            if not connect and not _file_endpoints(net.config_file, "connect", mode):
                raise SessionConfigError(
                    "network.connect=() is invalid: allowed the router's endpoints (e.g. "
                    "--connect tcp/HOST:7447) when network.learner_mode='client'"
                )
    else:
        mode, listen = net.mode, ()
        connect = net.connect or _file_endpoints(net.config_file, "connect", mode) or net.listen
    try:
        settings = ZenohSettings(
            mode=cast(Mode, mode),  # validated by ZenohSettings
            listen=listen,
            connect=connect,
            config_file=net.config_file or None,
            overrides=access_overrides(role, mode, access, process_id),
            lease_ms=net.lease_ms,
            reconnect_max_ms=net.reconnect_max_ms,
        )
    except ValueError as e:
        raise SessionConfigError(f"network: {e}") from None
    # A client cannot open before its router (the learner) is up: retry for `wait_s`.
    if wait_s is None:
        wait_s = net.router_wait_s
    deadline = time.monotonic() + (0.0 if role == "learner" else wait_s)
    waiting = False
    while True:
        try:
            return ZenohTransport(settings)
        except RuntimeError as e:
            if time.monotonic() >= deadline:
                raise
            if not waiting:  # say it once: on another host a wrong address looks like a hang
                logging.getLogger("mvd").info(
                    "waiting up to %.0f s for the learner/router at %s", wait_s, list(connect)
                )
                waiting = True
            logging.getLogger("mvd").debug("waiting for the learner/router: %s", e)
            if stop is None:
                time.sleep(RETRY_S)
            elif stop.wait(RETRY_S):
                raise SessionStoppedError(
                    f"stopped while waiting for the learner/router at {list(connect)}"
                ) from None


def access_overrides(
    role: str,
    mode: str,
    access: str | os.PathLike[str] | None = None,
    process_id: str | None = None,
) -> tuple[tuple[str, str], ...]:
    """The Zenoh config overrides of a `role` session in `mode` under access control: none
    without an access folder (`access` or `MVD_ACCESS_DIR`); a router requires the folder's
    users and applies its rules (and presents the role's own credentials, for a router it
    connects to). ValueError when the folder lacks what is needed."""
    given = access if access is not None else os.environ.get(ACCESS_ENV) or None
    if given is None:
        return ()
    folder = os.fspath(given)
    if role == "actor" and process_id is None:
        raise ValueError("an actor's session under access control needs its process_id")
    own = acl.client_overrides(folder, acl.principal_for(role, process_id))
    return (*own, *acl.router_overrides(folder)) if mode == "router" else own


def _file_endpoints(config_file: str, what: str, mode: str) -> tuple[str, ...]:
    """The `what` ('listen'/'connect') endpoints a Zenoh json5 file gives a `mode` session."""
    if not config_file:
        return ()
    try:
        value = json.loads(zenoh.Config.from_file(config_file).get_json(f"{what}/endpoints"))
    except (zenoh.ZError, ValueError) as e:
        raise SessionConfigError(f"network.config_file={config_file!r} is invalid: {e}") from None
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        value = value.get(mode)
    return tuple(value or ())
