"""Learner checkpoints: atomic (temporary file, fsync, rename), the last K readable kept.

The replay goes beside the checkpoint in its own file (`learner-N.<hash>.replay`), named by its
content; a checkpoint that does not read is moved aside (`*.corrupt`) and the one before it
used. The format and the rules in full: docs/design/mvd.checkpoint.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import threading
import zipfile
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, BinaryIO, TypeVar

import numpy as np
import torch
import zstandard

PREFIX = "learner-"
SUFFIX = ".pt"
REPLAY_SUFFIX = ".replay"
MAGIC = b"MVDRPLY1"
FORMAT = 1
LEVEL = 1
"""zstd level: 1 and 3 give nearly the same size on rendered frames, 1 is faster (BENCHMARKS.md)."""
BLOCK_BYTES = 8 << 20
_DTYPE_KINDS = "biufU"
_TRAILER = struct.Struct("<Q8s")
_T = TypeVar("_T")
_R = TypeVar("_R")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated or corrupt (the message names it)."""


class CheckpointWriteError(CheckpointError):
    """A checkpoint could not be written (disk full, I/O error): its temporary files are gone
    and nothing older was touched; the message names the file and the OS error."""


class NoReadableCheckpointError(CheckpointError):
    """A run folder holds checkpoints but none is readable: starting over would silently throw
    the run away, so the learner refuses unless told to (`Learner.resume(fresh=True)`)."""


CORRUPT_SUFFIX = ".corrupt"
"""Appended to a checkpoint (and its replay) that does not read back: kept, never deleted."""


def checkpoint_path(folder: Path, updates: int) -> Path:
    return folder / f"{PREFIX}{updates:010d}{SUFFIX}"


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoints in a folder, oldest first."""
    return sorted(folder.glob(f"{PREFIX}*{SUFFIX}"))


def corrupt_checkpoints(folder: Path) -> list[Path]:
    """Checkpoints moved aside as unreadable (`learner-*.pt.corrupt`), oldest first."""
    return sorted(folder.glob(f"{PREFIX}*{SUFFIX}{CORRUPT_SUFFIX}"))


def move_aside(path: Path, *, replay_only: bool = False) -> list[Path]:
    """Rename the checkpoint `path` and its replay file(s) to `*.corrupt` (only the replays
    with `replay_only`); the new paths. Never deletes: a person may still rescue them."""
    files = [] if replay_only else [path]
    files += sorted(path.parent.glob(f"{path.stem}.*{REPLAY_SUFFIX}"))
    moved = []
    for f in files:
        target = f.with_name(f.name + CORRUPT_SUFFIX)
        try:
            os.replace(f, target)
        except FileNotFoundError:
            continue
        moved.append(target)
    return moved


def check_readable(path: Path, verified: set[tuple[str, int, int]] | None = None) -> None:
    """CheckpointError unless the checkpoint at `path` reads: every member of its zip archive
    passes its CRC, it holds a learner state (loaded memory-mapped: no tensor is read), and the
    replay it names (if any) is there with its recorded size (not hashed). About 0.25 s for a
    194 MB .pt, little memory; cheap enough for every prune. `verified`: (name, size, mtime)
    of files already checked, skipped and added to (a learner's saves share one)."""
    try:
        st = path.stat()
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} is missing ({e})") from e
    stamp = (path.name, st.st_size, st.st_mtime_ns)
    if verified is not None and stamp in verified:
        return
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile, zlib.error, EOFError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e})") from e
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is corrupt (CRC of {bad} differs)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # torch raises many types for damaged archives
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or "counters" not in state:
        raise CheckpointError(f"checkpoint {path} does not hold a learner state")
    file = replay_file(path, state)
    if file is not None:
        try:
            size = file.stat().st_size
        except OSError as e:
            raise CheckpointError(f"replay {file} of checkpoint {path} is missing ({e})") from e
        if size != state["replay"].get("bytes"):
            raise CheckpointError(f"replay {file} has {size} bytes: expected {state['replay']}")
    if verified is not None:
        verified.add(stamp)


def replay_threads() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def save_checkpoint(
    folder: Path,
    updates: int,
    state: dict[str, Any],
    keep: int,
    *,
    replay: Mapping[str, np.ndarray] | None = None,
    level: int = LEVEL,
    threads: int | None = None,
    log: Callable[[str], object] = print,
    opener: Callable[[Path], BinaryIO] | None = None,
    verified: set[tuple[str, int, int]] | None = None,
) -> Path:
    """Write `state` (and `replay`, the arrays of `ReplayBuffer.state_dict()`, if given) as the
    checkpoint at `updates`, read the new .pt back, then prune (`_prune`: the newest `keep`
    readable checkpoints stay, unreadable ones are moved aside, `log` says so).

    A write error (disk full...) raises `CheckpointWriteError` after removing this save's
    temporary files; nothing older is touched or pruned. `opener` opens a file for binary
    writing (default `Path.open("wb")`; tests inject a failing one). `verified`: see
    `check_readable` (a learner passes one set to all its saves: each file is checked once).
    The replay arrays are read while this runs: they may be views of a live buffer that nothing
    writes to meanwhile (the learner's loop is single-threaded)."""
    open_wb = opener or (lambda p: p.open("wb"))
    folder.mkdir(parents=True, exist_ok=True)
    path = checkpoint_path(folder, updates)
    state = {k: v for k, v in state.items() if k != "replay"}
    new_replay: Path | None = None
    tmps = [path.with_suffix(REPLAY_SUFFIX + ".tmp"), path.with_suffix(".tmp")]
    try:
        if replay is not None:
            with open_wb(tmps[0]) as f:
                size, digest = write_replay(f, replay, level=level, threads=threads)
                f.flush()
                os.fsync(f.fileno())
            name = f"{path.stem}.{digest[:16]}{REPLAY_SUFFIX}"
            # the same name already there is the same content, named by an older .pt: keep it
            new_replay = None if (folder / name).exists() else folder / name
            os.replace(tmps[0], folder / name)
            _fsync_dir(folder)  # the replay's name is durable before the .pt that names it
            state["replay"] = {"format": FORMAT, "file": name, "bytes": size, "sha256": digest}
        buf = io.BytesIO()
        torch.save(state, buf)
        with open_wb(tmps[1]) as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmps[1], path)
        _fsync_dir(folder)
    except OSError as e:
        for t in tmps:  # GBs of a partial file, on a disk that may be full
            t.unlink(missing_ok=True)
        if new_replay is not None and not path.exists():
            new_replay.unlink(missing_ok=True)
        raise CheckpointWriteError(
            f"checkpoint {path} not written ({type(e).__name__}: {e}); older checkpoints kept"
        ) from e
    except BaseException:
        for t in tmps:
            t.unlink(missing_ok=True)
        raise
    try:
        check_readable(path, verified)
    except CheckpointError as e:
        moved = move_aside(path)
        raise CheckpointWriteError(
            f"checkpoint {path} does not read back ({e}); moved aside as "
            f"{', '.join(p.name for p in moved)}; older checkpoints kept"
        ) from e
    _prune(folder, keep, path, state.get("replay", {}).get("file"), log, verified)
    return path


def _fsync_dir(folder: Path) -> None:
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _prune(
    folder: Path,
    keep: int,
    newest: Path,
    newest_replay: str | None,
    log: Callable[[str], object],
    verified: set[tuple[str, int, int]] | None,
) -> None:
    """Keep `newest` (just written and read back) and the next `keep - 1` readable checkpoints
    (by update count); move the unreadable ones met aside (`*.corrupt`, reported); delete only
    readable ones beyond those (the .pt first, so that no .pt is left naming a missing replay).
    So a corrupt or higher-numbered file never costs a good checkpoint and at least one
    readable checkpoint always stays. Then every replay no kept .pt can name goes: those of
    removed checkpoints, those a crash left without their .pt, and the ones the newest .pt
    replaced; and stale temporary files of interrupted saves."""
    kept = 1
    for old in reversed(list_checkpoints(folder)):
        if old == newest:
            continue
        try:
            check_readable(old, verified)
        except CheckpointError as e:
            moved = move_aside(old)
            log(f"{e}; moved aside as {', '.join(p.name for p in moved)}")
            continue
        if kept < keep:
            kept += 1
        else:
            old.unlink(missing_ok=True)
    names = {p.stem for p in list_checkpoints(folder)}
    for r in folder.glob(f"{PREFIX}*{REPLAY_SUFFIX}"):
        stem = r.name.split(".", 1)[0]
        if stem not in names or (stem == newest.stem and r.name != newest_replay):
            r.unlink(missing_ok=True)
    for t in folder.glob(f"{PREFIX}*.tmp"):
        t.unlink(missing_ok=True)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The .pt alone (cheap: its replay, if any, is not read)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated/corrupt zip archives
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or "counters" not in state:
        raise CheckpointError(f"checkpoint {path} does not hold a learner state")
    return state


def find_checkpoint(path: Path, log: Any = print) -> tuple[Path, dict[str, Any]]:
    """A checkpoint file, or the newest readable one (`load_latest`) of a run folder
    (runs/<run>) or of a checkpoints folder: what a reader (policy server, export, saliency)
    takes from a path a user gave. CheckpointError naming the path otherwise."""
    path = Path(path)
    if path.is_file():
        return path, load_checkpoint(path)
    if not path.is_dir():
        raise CheckpointError(f"{path} is neither a checkpoint file nor a run folder")
    folder = path / "checkpoints" if (path / "checkpoints").is_dir() else path
    found = load_latest(folder, log=log)
    if found is None:
        raise CheckpointError(f"no readable checkpoint (learner-*.pt) in {folder}")
    return found


def load_latest(
    folder: Path, log: Any = print, *, replay: bool = False, quarantine: bool = False
) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint; a corrupt one is reported and the previous one used.

    replay=True: a checkpoint that names a replay also needs that file intact (size and SHA-256,
    one read of the file); one whose replay is missing or corrupt is passed over the same way.
    quarantine=True (the learner's resume, never a reader such as a policy server): what is
    passed over is moved aside as `*.corrupt`, so that pruning never counts it (a .pt that
    loads but whose replay does not keeps its .pt; only the replay is moved aside).
    """
    for path in reversed(list_checkpoints(folder)):
        try:
            state = load_checkpoint(path)
        except CheckpointError as e:
            moved = move_aside(path) if quarantine else []
            aside = f" (moved aside as {', '.join(p.name for p in moved)})" if moved else ""
            log(f"{e}{aside}; falling back to the previous checkpoint")
            continue
        try:
            if replay:
                verify_replay(path, state)
            return path, state
        except CheckpointError as e:
            moved = move_aside(path, replay_only=True) if quarantine else []
            aside = f" (moved aside as {', '.join(p.name for p in moved)})" if moved else ""
            log(f"{e}{aside}; falling back to the previous checkpoint")
    return None


# -- the replay file ---------------------------------------------------------------------------


def replay_file(path: Path, state: Mapping[str, Any]) -> Path | None:
    """The replay file a checkpoint names (None: it carries none)."""
    entry = state.get("replay")
    if entry is None:
        return None
    if not isinstance(entry, Mapping) or not isinstance(entry.get("file"), str):
        raise CheckpointError(f"checkpoint {path} names its replay in a way this code can't read")
    name = entry["file"]
    if Path(name).name != name or not name.startswith(path.stem + "."):
        raise CheckpointError(f"checkpoint {path} names a replay {name!r} that is not its own")
    return path.parent / name


def verify_replay(path: Path, state: Mapping[str, Any]) -> None:
    """CheckpointError unless the replay the checkpoint at `path` names (if any) exists with the
    size and SHA-256 recorded in it."""
    file = replay_file(path, state)
    if file is None:
        return
    entry = state["replay"]
    if entry.get("format") != FORMAT:
        raise CheckpointError(f"replay {file} has format {entry.get('format')}, not {FORMAT}")
    try:
        size = file.stat().st_size
    except OSError as e:
        raise CheckpointError(f"replay {file} of checkpoint {path} is missing ({e})") from e
    if size != entry.get("bytes"):
        raise CheckpointError(f"replay {file} has {size} bytes: expected {entry.get('bytes')}")
    h = hashlib.sha256()
    with file.open("rb") as f:
        while chunk := f.read(8 << 20):
            h.update(chunk)
    if h.hexdigest() != entry.get("sha256"):
        raise CheckpointError(f"replay {file} is corrupt (SHA-256 differs from its checkpoint's)")


def read_replay(
    path: Path, state: Mapping[str, Any], *, threads: int | None = None
) -> dict[str, np.ndarray | Iterator[np.ndarray]] | None:
    """The replay arrays of the checkpoint at `path` (None: it carries none), for
    `ReplayBuffer.load_state_dict`. Arrays of one block are decoded here; larger ones (frames)
    come as iterators of row blocks, decoded on threads as they are consumed. Call
    `verify_replay` first (or `load_latest(replay=True)`): this checks structure and zstd
    checksums, not the file's hash."""
    file = replay_file(path, state)
    return None if file is None else read_arrays(file, threads=threads)


def write_replay(
    f: BinaryIO,
    arrays: Mapping[str, np.ndarray],
    *,
    level: int = LEVEL,
    threads: int | None = None,
) -> tuple[int, str]:
    """Write `arrays` to the open binary file `f` in the replay format; (bytes, SHA-256 hex)."""
    h = hashlib.sha256()
    size = 0

    def put(b: bytes | memoryview) -> None:
        nonlocal size
        f.write(b)
        h.update(b)
        size += len(b)

    entries: list[dict[str, Any]] = []
    jobs: list[tuple[dict[str, Any], np.ndarray]] = []
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.ndim < 1 or a.dtype.kind not in _DTYPE_KINDS:
            raise ValueError(f"replay array {name}: {a.dtype} {a.shape} cannot be stored")
        entry: dict[str, Any] = {
            "name": name,
            "dtype": a.dtype.str,
            "shape": list(a.shape),
            "blocks": [],
        }
        entries.append(entry)
        if a.nbytes:
            step = max(1, BLOCK_BYTES // (a.nbytes // len(a)))
            jobs += [(entry, a[i : i + step]) for i in range(0, len(a), step)]

    local = threading.local()

    def compress(job: tuple[dict[str, Any], np.ndarray]) -> tuple[dict[str, Any], int, bytes]:
        if not hasattr(local, "cctx"):  # a ZstdCompressor is not thread-safe: one per thread
            local.cctx = zstandard.ZstdCompressor(level=level, write_checksum=True)
        entry, rows = job
        return entry, len(rows), local.cctx.compress(rows)

    put(MAGIC)
    for entry, n_rows, blob in _ordered_map(compress, jobs, threads or replay_threads()):
        entry["blocks"].append([size, len(blob), n_rows])
        put(blob)
    index = json.dumps({"format": FORMAT, "arrays": entries}).encode()
    put(index)
    put(_TRAILER.pack(len(index), MAGIC))
    return size, h.hexdigest()


def read_arrays(
    file: Path, *, threads: int | None = None
) -> dict[str, np.ndarray | Iterator[np.ndarray]]:
    """Read a replay file (see `read_replay`); CheckpointError naming it if it is malformed."""
    try:
        with file.open("rb") as f:
            entries = _read_index(f, file.stat().st_size)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"replay {file} is unreadable ({type(e).__name__}: {e})") from e
    out: dict[str, np.ndarray | Iterator[np.ndarray]] = {}
    for name, dtype, shape, blocks in entries:
        if not blocks:
            out[name] = np.zeros(shape, dtype)
        elif len(blocks) == 1:
            (out[name],) = _blocks(file, dtype, shape, blocks, 1)
        else:
            out[name] = _blocks(file, dtype, shape, blocks, threads or replay_threads())
    return out


Entry = tuple[str, np.dtype[Any], tuple[int, ...], list[tuple[int, int, int]]]


def _read_index(f: BinaryIO, size: int) -> list[Entry]:
    if size < len(MAGIC) + _TRAILER.size or f.read(len(MAGIC)) != MAGIC:
        raise ValueError("not a replay file (no magic number at its start)")
    f.seek(size - _TRAILER.size)
    n_index, magic = _TRAILER.unpack(f.read(_TRAILER.size))
    data_end = size - _TRAILER.size - n_index
    if magic != MAGIC or data_end < len(MAGIC):
        raise ValueError("truncated (no index at its end)")
    f.seek(data_end)
    index = json.loads(f.read(n_index))
    if index.get("format") != FORMAT:
        raise ValueError(f"format {index.get('format')!r}, expected {FORMAT}")
    entries: list[Entry] = []
    for e in index["arrays"]:
        dtype = np.dtype(str(e["dtype"]))
        shape = tuple(int(v) for v in e["shape"])
        if dtype.kind not in _DTYPE_KINDS or not shape or min(shape) < 0:
            raise ValueError(f"array {e['name']!r} is {dtype} {shape}")
        blocks = [(int(o), int(n), int(r)) for o, n, r in e["blocks"]]
        for o, n, r in blocks:
            if o < len(MAGIC) or n < 0 or o + n > data_end or r < 1:
                raise ValueError(f"array {e['name']!r} has a block outside the data")
        rows = sum(r for _, _, r in blocks)
        if rows != (shape[0] if blocks else 0) or (not blocks and np.prod(shape) > 0):
            raise ValueError(f"array {e['name']!r}: blocks hold {rows} rows of {shape}")
        entries.append((str(e["name"]), dtype, shape, blocks))
    return entries


def _blocks(
    file: Path,
    dtype: np.dtype[Any],
    shape: tuple[int, ...],
    blocks: list[tuple[int, int, int]],
    threads: int,
) -> Iterator[np.ndarray]:
    """An array's row blocks, decoded in order (on `threads` threads, a few blocks ahead)."""
    row_bytes = dtype.itemsize * int(np.prod(shape[1:]))
    local = threading.local()

    def decode(job: tuple[bytes, int]) -> np.ndarray:
        blob, rows = job
        if not hasattr(local, "dctx"):
            local.dctx = zstandard.ZstdDecompressor()
        try:
            raw = local.dctx.decompress(blob, max_output_size=rows * row_bytes)
        except zstandard.ZstdError as e:
            raise CheckpointError(f"replay {file} has a corrupt block ({e})") from e
        if len(raw) != rows * row_bytes:
            raise CheckpointError(f"replay {file} has a block of {len(raw)} bytes")
        return np.frombuffer(raw, dtype).reshape(rows, *shape[1:])

    def read() -> Iterator[tuple[bytes, int]]:
        with file.open("rb") as f:
            for offset, n, rows in blocks:
                f.seek(offset)
                blob = f.read(n)
                if len(blob) != n:
                    raise CheckpointError(f"replay {file} is truncated")
                yield blob, rows

    return _ordered_map(decode, read(), threads)


def _ordered_map(fn: Callable[[_T], _R], items: Iterable[_T], threads: int) -> Iterator[_R]:
    """fn over items on a thread pool (zstd releases the GIL), results in order, at most
    2 * threads in flight so that memory stays bounded whatever the consumer's pace."""
    if threads <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="replay-zstd") as pool:
        pending: deque[Future[_R]] = deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
