"""flock(2) locks held by a live process: a run folder's `supervisor.lock` and `learner.lock`
(`deploy.runs`, `learner.worker`) say who runs it; a killed holder leaves no stale lock."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO


def try_lock(path: str | Path) -> IO[str] | None:
    """Take the flock(2) of `path` (created) and write this pid into it; the open file holds the
    lock until it is closed or the process ends (so a killed holder leaves no stale lock).
    None when another process holds it."""
    f = Path(path).open("a+")  # noqa: SIM115 (kept open: it holds the lock)
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def lock_holder(path: str | Path) -> int | None:
    """The pid holding the flock of `path` (0 if unreadable), or None when nobody holds it."""
    p = Path(path)
    if not p.is_file():
        return None
    with p.open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            text = f.read().strip()
            return int(text) if text.isdigit() else 0
        fcntl.flock(f, fcntl.LOCK_UN)
    return None


__all__ = ["lock_holder", "try_lock"]
