"""What every role process does the same way: logging, stop signals, opening its transport.

Used by the learner, actor and evaluator entry points (`python -m learner`, `python -m actors`).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from typing import Any, Literal, TextIO

import zenoh

from mvd.config import ConfigError, NetworkConfig
from protocol import access as acl
from protocol.zenoh_transport import ZenohSettings, ZenohTransport

Role = Literal["learner", "actor", "evaluator", "supervisor", "status", "policy_server"]

ACCESS_ENV = "MVD_ACCESS_DIR"
"""Environment variable naming a run's access folder (`protocol.access`), used by
`open_transport` when no `access=` is given: how a supervisor switches its children on."""


EXIT_NO_READABLE_CHECKPOINT = 3
"""The learner's exit status when its run has checkpoints but none reads (not restarted:
`up --fresh` starts the run over)."""

PARENT_ENV = "MVD_PARENT_PID"
"""Set by the supervisor: its pid, which its children die with (`die_with_parent`)."""
_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """SIGTERM this process when the supervisor named by MVD_PARENT_PID dies, SIGKILL included
    (Linux `prctl(PR_SET_PDEATHSIG)`): no orphan trains on, holding the run's port. The role
    stops as on Ctrl-C (the learner writes its final checkpoint). A parent already gone before
    the call is handled too. Nothing happens without the variable, or off Linux."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not parent.isdigit():
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the supervisor died before the prctl
        os.kill(os.getpid(), signal.SIGTERM)


class LossyStream:
    """A text stream whose writes never raise: on a full disk a process loses log lines, not
    its life (a role's stdout and stderr are its log file, written unbuffered). `failed`
    counts the writes that did not reach the file."""

    def __init__(self, raw: TextIO) -> None:
        self.raw = raw
        self.failed = 0

    def write(self, text: str) -> int:
        try:
            return self.raw.write(text)
        except OSError:
            self.failed += 1
            return len(text)

    def flush(self) -> None:
        try:
            self.raw.flush()
        except OSError:
            self.failed += 1

    def __getattr__(self, name: str) -> Any:  # fileno, isatty, encoding...
        return getattr(self.raw, name)


def setup_logging(name: str) -> None:
    die_with_parent()  # every role process starts here
    for stream in ("stdout", "stderr"):
        raw = getattr(sys, stream)
        if raw is not None and not isinstance(raw, LossyStream) and not raw.isatty():
            setattr(sys, stream, LossyStream(raw))
    logging.basicConfig(
        level=os.environ.get("MVD_LOG_LEVEL", "INFO"),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: loops check it and shut down cleanly."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("mvd").info("received signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def open_transport(
    net: NetworkConfig,
    role: Role,
    *,
    wait_s: float = 120.0,
    access: str | os.PathLike[str] | None = None,
    process_id: str | None = None,
) -> ZenohTransport:
    """A Zenoh session for `role`. The learner listens on `net.listen` in `net.learner_mode`
    (a router by default: Zenoh peers do not forward for each other without scouting, so on
    one machine the learner's session routes between the clients), connecting to
    `net.connect` if given (a real router). In `learner_mode='client'` it does not listen (a
    client needs no listener, and one on `net.listen` would take a router's port on the same
    host). Every other role is a `net.mode` session (client) connected to `net.connect`, else
    to the `net.config_file`'s connect endpoints, else to the learner's listen endpoints.
    Multicast scouting is always off. Raises ConfigError for endpoints that cannot work.

    Access control (opt-in): with `access` (a folder written by
    `protocol.access.write_credentials`; default: the `MVD_ACCESS_DIR` environment variable,
    unset = no access control, as before) the session authenticates as `role` (actors as
    `process_id`, e.g. "actor0"), and the learner's router session requires every other
    session to authenticate and applies the per-role rules generated from `keys.wiring()`."""
    if net.config_file and not os.path.isfile(net.config_file):
        raise ConfigError(
            f"network.config_file={net.config_file!r} is invalid: no such file (a relative "
            f"path is from the working directory, {os.getcwd()})"
        )
    if role == "learner":
        mode, listen, connect = net.learner_mode, net.listen, net.connect
        if mode == "client":
            listen = ()
            if not connect and not _file_endpoints(net.config_file, "connect", mode):
                raise ConfigError(
                    "network.connect=() is invalid: allowed the router's endpoints (e.g. "
                    "--connect tcp/HOST:7447) when network.learner_mode='client'"
                )
    else:
        mode, listen = net.mode, ()
        connect = net.connect or _file_endpoints(net.config_file, "connect", mode) or net.listen
    try:
        settings = ZenohSettings(
            mode=mode,
            listen=listen,
            connect=connect,
            config_file=net.config_file or None,
            overrides=access_overrides(role, mode, access, process_id),
        )
    except ValueError as e:
        raise ConfigError(f"network: {e}") from None
    # A client cannot open before its router (the learner) is up: retry for `wait_s`.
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
            time.sleep(0.5)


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
        raise ConfigError(f"network.config_file={config_file!r} is invalid: {e}") from None
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        value = value.get(mode)
    return tuple(value or ())
