"""Disk full (issue 17): CSV rows are held and written once there is room, never half a row;
a role process whose log is on a full device goes on; the supervisor's console says so."""

from __future__ import annotations

import csv
import errno
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from mvd import runlog
from mvd.runlog import CsvLog

pytestmark = pytest.mark.timeout(60)
COLUMNS = ("env_steps", "note")


def rows_of(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_failed_writes_are_held_then_written_in_order(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The disk (not what this test is about) is a write that puts part of its bytes in the
    file and then fails with ENOSPC, as a real one does."""
    path = tmp_path / "progress.csv"
    log = CsvLog(path, COLUMNS)
    assert log.append({"env_steps": 1, "note": "before"})
    full = {"on": True}
    real_write = os.write

    def write(fd: int, data: bytes) -> int:
        if full["on"]:
            real_write(fd, data[: len(data) // 2])  # half of it lands, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(runlog.os, "write", write)
    for step in (2, 3, 4):
        assert not log.append({"env_steps": step, "note": "while full"})
    assert log.write_errors == 3 and len(log.pending) == 3
    assert "No space left on device" in log.last_error
    assert [r["env_steps"] for r in rows_of(path)] == ["1"]  # no half row in the file
    full["on"] = False
    assert log.append({"env_steps": 5, "note": "room again"})
    assert [r["env_steps"] for r in rows_of(path)] == ["1", "2", "3", "4", "5"]
    assert not log.pending and log.lost == 0


def test_held_rows_are_bounded_and_the_excess_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = CsvLog(tmp_path / "e.csv", COLUMNS, max_pending=2)

    def fail(fd: int, data: bytes) -> int:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(runlog.os, "write", fail)
    for step in range(5):
        log.append({"env_steps": step})
    assert log.lost == 3 and [r["env_steps"] for r in log.pending] == [3, 4]
    monkeypatch.undo()
    assert log.append({"env_steps": 5})  # the newest two rows: the held 4 and this one
    assert [r["env_steps"] for r in rows_of(tmp_path / "e.csv")] == ["4", "5"]
    assert log.lost == 4


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 64 KiB filesystem (tmpfs; needs root and mount(2), else the test is skipped)."""
    where = tmp_path / "disk"
    where.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False, timeout=30)


def test_a_real_full_disk_loses_no_row(tiny_disk: Path) -> None:
    path = tiny_disk / "progress.csv"
    log = CsvLog(path, COLUMNS)
    assert log.append({"env_steps": 0, "note": "x" * 100})
    ballast = tiny_disk / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT)
    try:  # fill the disk to its last byte
        with pytest.raises(OSError):
            while True:
                os.write(fd, b"\0" * 512)
    finally:
        os.close(fd)
    held = [log.append({"env_steps": s, "note": "x" * 5000}) for s in range(1, 4)]
    assert held == [False, False, False] and log.write_errors == 3
    assert [r["env_steps"] for r in rows_of(path)] == ["0"]
    ballast.unlink()
    assert log.append({"env_steps": 4, "note": "room"})
    assert [r["env_steps"] for r in rows_of(path)] == ["0", "1", "2", "3", "4"]


def test_a_role_whose_log_is_on_a_full_device_goes_on() -> None:
    """stdout and stderr on /dev/full (every write fails with ENOSPC), unbuffered as the
    supervisor starts its children: print and logging after setup_logging do not kill it."""
    code = (
        "import logging, sys\n"
        "from runtime.process import setup_logging\n"
        "setup_logging('learner')\n"
        "print('resuming run x from checkpoint 3')\n"
        "logging.getLogger('mvd').warning('a warning')\n"
        "sys.stdout.flush()\n"
        "assert sys.stdout.failed >= 1 and sys.stderr.failed >= 1\n"
        "sys.exit(7)\n"
    )
    with open("/dev/full", "w") as full:
        done = subprocess.run(
            [sys.executable, "-c", code],
            stdout=full,
            stderr=full,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            timeout=60,
        )
    assert done.returncode == 7  # reached its end (an assertion error would be 1)


def test_tensorboard_on_a_full_disk_says_it_once_and_resumes(
    tiny_disk: Path, capfd: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """TensorBoard's writer thread dies on ENOSPC: no traceback for it (the learner's log had
    4,900 lines of them in a 24 s full-disk fault of the chaos schedule), one warning per retry
    interval, and scalars again in a new event file once there is room."""
    scalars = runlog.Scalars(tiny_disk / "tb", retry_s=2.0)
    scalars.add({"x": 1.0}, 0)
    scalars.flush()
    ballast = tiny_disk / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT)
    try:
        with pytest.raises(OSError):
            while True:
                os.write(fd, b"\0" * 512)
    finally:
        os.close(fd)
    for step in range(1, 200):
        scalars.add({"x": float(step), "y": 2.0 * step}, step)
        scalars.flush()
    assert scalars.write_errors >= 1
    warnings = [r for r in caplog.records if "cannot write TensorBoard" in r.getMessage()]
    assert 1 <= len(warnings) <= 2, len(warnings)
    assert "Traceback" not in capfd.readouterr().err
    ballast.unlink()
    scalars.add({"x": 400.0}, 400)  # within retry_s of the last failure: not tried
    time.sleep(2.1)
    scalars.add({"x": 500.0}, 500)
    scalars.close()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    steps = set()
    for f in (tiny_disk / "tb").glob("events.*"):
        acc = EventAccumulator(str(f))
        acc.Reload()
        if "x" in acc.Tags()["scalars"]:
            steps |= {e.step for e in acc.Scalars("x")}
    assert {0, 500} <= steps and 400 not in steps, steps
