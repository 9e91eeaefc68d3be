"""Learner checkpoints: atomic (temporary file, fsync, rename), the last K kept.

A checkpoint is one `torch.save` of the learner's state dict (tensors, plain numbers, dicts) plus
the resolved config. Loading uses `weights_only=True`: a checkpoint file is data, never code.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

PREFIX = "learner-"
SUFFIX = ".pt"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated or corrupt (the message names it)."""


def checkpoint_path(folder: Path, updates: int) -> Path:
    return folder / f"{PREFIX}{updates:010d}{SUFFIX}"


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoints in a folder, oldest first."""
    return sorted(folder.glob(f"{PREFIX}*{SUFFIX}"))


def save_checkpoint(folder: Path, updates: int, state: dict[str, Any], keep: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = checkpoint_path(folder, updates)
    buf = io.BytesIO()
    torch.save(state, buf)
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as f:
        f.write(buf.getbuffer())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    for old in list_checkpoints(folder)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated/corrupt zip archives
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or "counters" not in state:
        raise CheckpointError(f"checkpoint {path} does not hold a learner state")
    return state


def load_latest(folder: Path, log: Any = print) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint; a corrupt one is reported and the previous one used."""
    for path in reversed(list_checkpoints(folder)):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as e:
            log(f"{e}; falling back to the previous checkpoint")
    return None
