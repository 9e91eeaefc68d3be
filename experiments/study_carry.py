"""A study run that outlives its machine: the report commits a slim copy of each unfinished
run's newest checkpoint (`results/<study>/carry/<run>.pt`, the online networks without the
replay, the EMA targets or Adam's moments: `mvd.agents.state.slim_state`), and a study whose
state directory is gone resumes such a run from it rather than from zero.

Here a machine's disk lives 8-25 h and a 60k-step MVD run at 32 px takes ~17 h of it: before
this, its state was lost three times (results/panda-reach-32px/HISTORY.md). What a carried run
loses is stated, not hidden: the steps after the carry, the replay (the learner refills
`learner.init_steps` of the policy's own steps before it updates again: `Counters.refill_until`),
the target networks' lag and Adam's moments. The record keeps it (`RunRecord.carried`), the
report's run table says it.

The design in full: docs/design/experiments.study_carry.md.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from experiments.records import now_iso

CARRY_DIR = "carry"
"""results/<study>/carry/: `<run>.pt` (a learner checkpoint without a replay) and `<run>.json`."""
STEP_COLUMNS = {"progress.csv": "env_steps", "eval.csv": "env_step", "episodes.csv": "env_steps"}
"""The run's CSVs restored with a carry, and the column that says which env step a row is at."""


@dataclass(frozen=True)
class Carry:
    run_id: str
    env_steps: int
    updates: int
    code_version: str
    """The code_version() the run trained under (a resume across a change is refused anyway)."""
    checkpoint: str
    """The run folder's checkpoint it was made from."""
    time: str
    bytes: int
    sha256: str


def carry_files(results_dir: Path, run_id: str) -> tuple[Path, Path]:
    return (results_dir / CARRY_DIR / f"{run_id}.pt", results_dir / CARRY_DIR / f"{run_id}.json")


def read_carry(results_dir: Path, run_id: str) -> Carry | None:
    """The carry of a run as its .json says (None: none, or a .json that does not read)."""
    pt, meta = carry_files(results_dir, run_id)
    try:
        data = json.loads(meta.read_text())
        carry = Carry(**{k: data[k] for k in Carry.__dataclass_fields__})
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return carry if pt.is_file() else None


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_carry(run_folder: Path, results_dir: Path, code_version: str, every: int) -> Carry | None:
    """Write the carry of the run in `run_folder` from its newest readable checkpoint, unless
    the carry there is of the same code version and fewer than `every` env steps behind
    (committed once per `every` steps: each is ~16 MB for the 32 px MVD run). The new Carry,
    or None when nothing was written."""
    from mvd.agents.state import slim_state
    from mvd.checkpoint import load_latest

    found = load_latest(run_folder / "checkpoints", log=lambda _: None)
    if found is None:
        return None
    path, state = found
    steps = int(state["counters"]["env_steps"])
    old = read_carry(results_dir, run_folder.name)
    if old is not None and old.code_version == code_version and steps < old.env_steps + every:
        return None
    import torch

    slim = {k: v for k, v in state.items() if k != "replay"}
    slim["agent"] = slim_state(state["agent"])
    buf = io.BytesIO()
    torch.save(slim, buf)
    data = buf.getvalue()
    carry = Carry(
        run_id=run_folder.name,
        env_steps=steps,
        updates=int(state["counters"]["updates"]),
        code_version=code_version,
        checkpoint=path.name,
        time=now_iso(),
        bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
    )
    pt, meta = carry_files(results_dir, run_folder.name)
    pt.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(pt, data)
    _atomic_write(meta, (json.dumps(asdict(carry), indent=1) + "\n").encode())
    return carry


def drop_carry(results_dir: Path, run_id: str) -> bool:
    """Remove a run's carry (the run finished: its results are its record); whether one was."""
    pt, meta = carry_files(results_dir, run_id)
    had = pt.exists() or meta.exists()
    pt.unlink(missing_ok=True)
    meta.unlink(missing_ok=True)
    return had


def _truncate_csv(src: Path, dest: Path, column: str, steps: int) -> int:
    """Copy `src` without its rows past `steps` (by `column`); the rows kept. A row whose step
    does not read is kept (it is not after the carry as far as anyone can tell)."""
    with src.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        dest.write_text("")
        return 0
    header, body = rows[0], rows[1:]
    k = header.index(column) if column in header else None
    kept = []
    for r in body:
        try:
            after = k is not None and float(r[k]) > steps
        except (ValueError, IndexError):
            after = False
        if not after:
            kept.append(r)
    with dest.open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows([header, *kept])
    return len(kept)


class CarryError(RuntimeError):
    """A carry that cannot be used (its checksum, its run's copy in results/): the message says
    which; the run starts over from zero as before carries."""


def restore_carry(
    results_dir: Path, run_id: str, run_folder: Path, code_version: str | None
) -> Carry | None:
    """Make `run_folder` (which must not exist) the run as its carry left it: config.json and
    the CSVs from results/<study>/runs/<run>/ (their rows after the carry's env steps dropped)
    and the carry as its one checkpoint. None when the run has no carry of `code_version`;
    CarryError when it has one that does not check out (nothing is written then)."""
    carry = read_carry(results_dir, run_id)
    if carry is None or carry.code_version != code_version:
        return None
    pt, _ = carry_files(results_dir, run_id)
    data = pt.read_bytes()
    if len(data) != carry.bytes or hashlib.sha256(data).hexdigest() != carry.sha256:
        raise CarryError(f"carry {pt}: size or SHA-256 differs from {pt.with_suffix('.json')}")
    copy = results_dir / "runs" / run_id
    if not (copy / "config.json").is_file():
        raise CarryError(f"carry {pt}: the run's copy {copy}/config.json is missing")
    if run_folder.exists():
        raise CarryError(f"carry {pt}: {run_folder} exists already")
    tmp = run_folder.with_name(run_folder.name + ".carry-tmp")
    (tmp / "checkpoints").mkdir(parents=True, exist_ok=True)
    (tmp / "config.json").write_bytes((copy / "config.json").read_bytes())
    for name, column in STEP_COLUMNS.items():
        if (copy / name).is_file():
            _truncate_csv(copy / name, tmp / name, column, carry.env_steps)
    (tmp / "checkpoints" / f"learner-{carry.updates:010d}.pt").write_bytes(data)
    os.replace(tmp, run_folder)
    return carry


__all__ = [
    "CARRY_DIR",
    "STEP_COLUMNS",
    "Carry",
    "CarryError",
    "carry_files",
    "drop_carry",
    "read_carry",
    "restore_carry",
    "write_carry",
]
