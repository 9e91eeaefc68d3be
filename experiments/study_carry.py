"""A study run that outlives its machine: a slim copy of each unfinished run's newest checkpoint
(the online networks without the replay, the EMA targets or Adam's moments:
`mvd.agents.state.slim_state`) and its CSVs, kept in the work tree
(`results/<study>/carry/<run>/`), from which a study whose state directory is gone resumes the
run rather than starting it over.

Here a machine's disk lives 8-25 h and a 60k-step MVD run at 32 px takes ~17 h of it: before
this, its state was lost three times (results/panda-reach-32px/HISTORY.md). `study run` writes
a run's carry once per `carry_every` env steps and when the run stops (a subprocess: the study
process does not import torch); `study report` writes any that is due and drops those of
finished runs; committing them is what makes them outlive the machine. What a carried run
loses is stated, not hidden: the steps after the carry, the replay (the learner refills
`learner.init_steps` of the policy's own steps before it updates again:
`Counters.refill_until`), the target networks' lag and Adam's moments. The record keeps it
(`RunRecord.carried`), the report's run table says it.

The design in full: docs/design/experiments.study_carry.md.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from experiments.records import now_iso

CARRY_DIR = "carry"
"""results/<study>/carry/<run>/: `learner.pt` (a learner checkpoint without a replay),
`carry.json` (`Carry`), the run's config.json and CSVs as they were then."""
CHECKPOINT = "learner.pt"
META = "carry.json"
STEP_COLUMNS = {"progress.csv": "env_steps", "eval.csv": "env_step", "episodes.csv": "env_steps"}
"""The run's CSVs a carry holds, and the column that says which env step a row is at."""
MAX_PROGRESS_ROWS = 2000
"""progress.csv copies (the report's, a carry's) keep at most this many rows (`thin_csv`)."""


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


def carry_dir(results_dir: Path, run_id: str) -> Path:
    return results_dir / CARRY_DIR / run_id


def read_carry(results_dir: Path, run_id: str) -> Carry | None:
    """The carry of a run as its carry.json says (None: none, or one that does not read)."""
    d = carry_dir(results_dir, run_id)
    try:
        data = json.loads((d / META).read_text())
        carry = Carry(**{k: data[k] for k in Carry.__dataclass_fields__})
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return carry if (d / CHECKPOINT).is_file() else None


def thin_csv(src: Path, dest: Path, max_rows: int = MAX_PROGRESS_ROWS) -> bool:
    """Copy a CSV keeping at most `max_rows` rows (evenly spaced, the last kept); True if
    thinned. Line-based: progress.csv has no quoted newlines."""
    lines = src.read_text().splitlines()
    header, body = lines[:1], lines[1:]
    thinned = len(body) > max_rows
    if thinned:
        every = -(-len(body) // max_rows)
        keep = body[::every]
        if keep[-1] != body[-1]:
            keep = [*keep[: max_rows - 1], body[-1]]
        body = keep
    dest.write_text("\n".join(header + body) + "\n")
    return thinned


def _truncate_csv(src: Path, dest: Path, column: str, steps: int) -> int:
    """Copy `src` without its rows past `steps` (by `column`); the rows kept. A row whose step
    does not read is kept (it is not after the carry as far as anyone can tell); a last line
    without its newline (a role appending to it now) is not."""
    with src.open(newline="") as f:
        text = f.read()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text, newline="")))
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


def write_carry(run_folder: Path, results_dir: Path, code_version: str, every: int) -> Carry | None:
    """Write the carry of the run in `run_folder` from its newest readable checkpoint, unless
    the carry there is of the same code version and is at the same env steps or fewer than
    `every` behind. The new Carry, or None when nothing was written. Written beside the old one
    and swapped in by renames: a carry folder is whole or the previous one."""
    from mvd.agents.state import slim_state
    from mvd.checkpoint import load_latest

    found = load_latest(run_folder / "checkpoints", log=lambda _: None)
    if found is None:
        return None
    path, state = found
    steps = int(state["counters"]["env_steps"])
    rid = run_folder.name
    old = read_carry(results_dir, rid)
    if (
        old is not None
        and old.code_version == code_version
        and (steps == old.env_steps or steps < old.env_steps + every)
    ):
        return None
    import torch

    slim = {k: v for k, v in state.items() if k != "replay"}
    slim["agent"] = slim_state(state["agent"])
    buf = io.BytesIO()
    torch.save(slim, buf)
    data = buf.getvalue()
    carry = Carry(
        run_id=rid,
        env_steps=steps,
        updates=int(state["counters"]["updates"]),
        code_version=code_version,
        checkpoint=path.name,
        time=now_iso(),
        bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
    )
    dest = carry_dir(results_dir, rid)
    tmp = dest.with_name(rid + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    with (tmp / CHECKPOINT).open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    (tmp / META).write_text(json.dumps(asdict(carry), indent=1) + "\n")
    if (run_folder / "config.json").is_file():
        shutil.copyfile(run_folder / "config.json", tmp / "config.json")
    for name, column in STEP_COLUMNS.items():
        if (run_folder / name).is_file():
            _truncate_csv(run_folder / name, tmp / name, column, steps)
    if (tmp / "progress.csv").is_file():
        thin_csv(tmp / "progress.csv", tmp / "progress.csv")
    old_dir = dest.with_name(rid + ".old")
    shutil.rmtree(old_dir, ignore_errors=True)
    if dest.exists():
        os.replace(dest, old_dir)
    os.replace(tmp, dest)
    shutil.rmtree(old_dir, ignore_errors=True)
    return carry


def drop_carry(results_dir: Path, run_id: str) -> bool:
    """Remove a run's carry (the run finished: its results are its record); whether one was."""
    d = carry_dir(results_dir, run_id)
    had = d.exists()
    shutil.rmtree(d, ignore_errors=True)
    return had


class CarryError(RuntimeError):
    """A carry that cannot be used (its checksum, its files): the message says which; the run
    starts over from zero as it did before carries."""


def restore_carry(
    results_dir: Path, run_id: str, run_folder: Path, code_version: str | None
) -> Carry | None:
    """Make `run_folder` (which must not exist) the run as its carry left it: its config.json
    and CSVs (cut at the carry's env steps when it was written) and the carry as its one
    checkpoint.
    None when the run has no carry of `code_version`; CarryError when it has one that does not
    check out (nothing is written then)."""
    carry = read_carry(results_dir, run_id)
    if carry is None or carry.code_version != code_version:
        return None
    src = carry_dir(results_dir, run_id)
    data = (src / CHECKPOINT).read_bytes()
    if len(data) != carry.bytes or hashlib.sha256(data).hexdigest() != carry.sha256:
        raise CarryError(f"carry {src}: {CHECKPOINT}'s size or SHA-256 differs from {META}")
    if not (src / "config.json").is_file():
        raise CarryError(f"carry {src}: config.json is missing")
    if run_folder.exists():
        raise CarryError(f"carry {src}: {run_folder} exists already")
    tmp = run_folder.with_name(run_folder.name + ".carry-tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "checkpoints").mkdir(parents=True)
    for name in ("config.json", *STEP_COLUMNS):
        if (src / name).is_file():
            shutil.copyfile(src / name, tmp / name)
    (tmp / "checkpoints" / f"learner-{carry.updates:010d}.pt").write_bytes(data)
    os.replace(tmp, run_folder)
    return carry


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m experiments.study_carry RUN_FOLDER RESULTS_DIR --code-version V`: what
    `study run` spawns to write a carry from the newest checkpoint newer than the last carry
    (torch stays out of the study process)."""
    ap = argparse.ArgumentParser(prog="python -m experiments.study_carry")
    ap.add_argument("run_folder", type=Path)
    ap.add_argument("results_dir", type=Path)
    ap.add_argument("--code-version", required=True)
    args = ap.parse_args(argv)
    carry = write_carry(args.run_folder, args.results_dir, args.code_version, every=0)
    if carry is not None:
        print(carry_line(carry))
    return 0


def carry_line(carry: Carry) -> str:
    return (
        f"{carry.run_id}: carry written at {carry.env_steps:,} env steps "
        f"({carry.bytes / 1e6:.1f} MB, from {carry.checkpoint})"
    )


__all__ = [
    "CARRY_DIR",
    "CHECKPOINT",
    "MAX_PROGRESS_ROWS",
    "META",
    "STEP_COLUMNS",
    "Carry",
    "CarryError",
    "carry_dir",
    "carry_line",
    "drop_carry",
    "main",
    "read_carry",
    "restore_carry",
    "thin_csv",
    "write_carry",
]

if __name__ == "__main__":
    raise SystemExit(main())
