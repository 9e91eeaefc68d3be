"""What every role process does the same way: logging that survives a full disk, stop
signals, dying with its supervisor, and the exit statuses the supervisor reads.

Every role process starts through `deploy.roles.run_role` (what `up` spawns and the
`mvd-cluster` role commands): `setup_logging` first, then its loop until `stop_on_signals()`'s
event is set. The role's Zenoh session is `protocol.session.open_transport`.
"""

from __future__ import annotations

import atexit
import gc
import logging
import os
import signal
import sys
import threading
from typing import Any, TextIO

EXIT_NO_READABLE_CHECKPOINT = 3
"""The learner's exit status when its run has checkpoints but none reads (not restarted:
`up --fresh` starts the run over)."""

EXIT_STOPPED = 130
"""A role stopped by SIGINT/SIGTERM before its session opened (still waiting for the learner),
as a shell reports Ctrl-C."""

PARENT_ENV = "MVD_PARENT_PID"
"""Set by the supervisor: its pid, which its children die with (`die_with_parent`)."""
_PR_SET_PDEATHSIG = 1


def exit_without_final_gc() -> None:
    """Skip the garbage collections of Python's shutdown when this process exits: with torch
    loaded (and torch._dynamo, which torch's optimisers import) they scan every object still
    alive, ~0.5-1 s of CPU for each process that exits (measured: `python -c "import torch,
    torch._dynamo"` 3.0 -> 2.3 s of CPU). `gc.freeze()` as the last exit handler hides those
    objects from the collector; the rest of the shutdown is unchanged (exit handlers, thread
    joins, flushed streams; objects are still freed as their references go). Called once by
    each entry point: `python -m deploy.roles` and the `mvd-cluster` script."""
    atexit.register(gc.freeze)  # handlers run last-registered first: this one runs last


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


def torch_threads(n: int) -> None:
    """Set this process's torch intra-op threads (`agent.threads`, `actor.threads`, `serve
    --threads`); 0 leaves torch's default (all cores). The one place a role sets them: a
    library object (an Agent, a Learner) never changes a process-wide setting."""
    if n > 0:
        import torch

        torch.set_num_threads(n)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: loops check it and shut down cleanly."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("mvd").info("received signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
