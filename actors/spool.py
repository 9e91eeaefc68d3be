"""An actor's outbox on disk (`actor.spool`): one file per chunk in the run folder's
`spool/<actor>/`, written when the chunk is stepped and removed once the learner's checkpoint
holds it. An actor process started again (after a crash, or its host's restart) takes its
predecessor's chunks from there and sends them first, so that a chunk the learner lacks is not
lost with the process that stepped it. A write error (a full disk) keeps the chunk in memory
only, counted in `errors` and said once."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from protocol import decode
from protocol.messages import TransitionChunk

log = logging.getLogger("mvd.actors")
SUFFIX = ".chunk"


class Spool:
    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.errors = 0
        """Chunks that could not be written (kept in memory only)."""
        self.unreadable = 0
        """Files left by a predecessor that did not decode as a chunk (moved aside)."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self._failed(e)

    def _path(self, position: int) -> Path:
        return self.folder / f"{position:020d}{SUFFIX}"

    def write(self, position: int, payload: bytes) -> bool:
        """Keep `payload` (an encoded chunk at stream `position`); False on a write error."""
        path = self._path(position)
        tmp = path.with_suffix(".tmp")
        try:
            with tmp.open("wb") as f:
                f.write(payload)
            os.replace(tmp, path)
            return True
        except OSError as e:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            self._failed(e)
            return False

    def _failed(self, e: OSError) -> None:
        self.errors += 1
        if self.errors == 1 or self.errors % 1000 == 0:
            log.warning(
                "cannot write the outbox's spool in %s: %s (%d chunk(s) in memory only)",
                self.folder,
                e,
                self.errors,
            )

    def remove(self, position: int) -> None:
        with contextlib.suppress(OSError):
            self._path(position).unlink(missing_ok=True)

    def load(self) -> list[tuple[int, bytes]]:
        """The chunks a predecessor left, oldest first: (stream position, payload). A file that
        does not decode as the chunk its name says is renamed `*.corrupt` and counted."""
        found: list[tuple[int, bytes]] = []
        try:
            paths = sorted(self.folder.glob(f"*{SUFFIX}"))
            for tmp in self.folder.glob("*.tmp"):  # a write the predecessor did not finish
                tmp.unlink(missing_ok=True)
        except OSError:
            return found
        for path in paths:
            try:
                payload = path.read_bytes()
                msg = decode(payload, expect=TransitionChunk)
                if msg.position != int(path.stem):
                    raise ValueError("not the chunk its name says")
            except (OSError, ValueError) as e:  # DecodeError is a ValueError
                self.unreadable += 1
                log.warning("spool file %s is unreadable (%s): set aside", path, e)
                with contextlib.suppress(OSError):
                    path.rename(path.with_suffix(".corrupt"))
                continue
            found.append((msg.position, payload))
        return found
