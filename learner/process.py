"""What every role process does the same way: logging, stop signals, opening its transport.

Used by the learner, actor and evaluator entry points (`python -m learner`, `python -m actors`).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from typing import Literal

from mvd.config import NetworkConfig
from protocol.zenoh_transport import ZenohSettings, ZenohTransport

Role = Literal["learner", "actor", "evaluator", "supervisor", "status", "policy_server"]


def setup_logging(name: str) -> None:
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


def open_transport(net: NetworkConfig, role: Role, *, wait_s: float = 120.0) -> ZenohTransport:
    """A Zenoh session for `role`. The learner listens on `net.listen` in `net.learner_mode`
    (a router by default: Zenoh peers do not forward for each other without scouting, so on
    one machine the learner's session routes between the clients), connecting to
    `net.connect` if given (a real router). Every other role is a `net.mode` session (client)
    connected to `net.connect`, or to the learner's listen endpoints. Multicast scouting is
    always off."""
    if role == "learner":
        mode, listen, connect = net.learner_mode, net.listen, net.connect
    else:
        mode, listen, connect = net.mode, (), net.connect or net.listen
    settings = ZenohSettings(
        mode=mode,
        listen=listen,
        connect=connect,
        config_file=net.config_file or None,
    )
    # A client cannot open before its router (the learner) is up: retry for `wait_s`.
    deadline = time.monotonic() + (0.0 if role == "learner" else wait_s)
    while True:
        try:
            return ZenohTransport(settings)
        except RuntimeError as e:
            if time.monotonic() >= deadline:
                raise
            logging.getLogger("mvd").debug("waiting for the learner/router: %s", e)
            time.sleep(0.5)
