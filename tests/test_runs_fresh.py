"""A learner that cannot start: a run whose checkpoints are all unreadable is not silently
started over (issue 17): `up` stops with one line that names `--fresh`; `up --fresh` starts it
over, the bad files kept. A learner that cannot listen ends `up` at once."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from cluster_helpers import EXE

from mvd.checkpoint import checkpoint_path
from mvd.config import preset, save_config
from mvd.runlog import run_dir


def up(runs: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            str(EXE),
            "up",
            "--run",
            "f",
            "--runs-dir",
            str(runs),
            "--actors",
            "1",
            "--no-live",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=200,
    )


@pytest.mark.timeout(420)
def test_unreadable_checkpoints_refuse_a_restart_until_fresh(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    # the folder a smoke run of 300 steps leaves (at QUICK's pace, no evaluators), its
    # checkpoints written over
    cfg = preset(
        "smoke",
        run_id="f",
        runs_dir=str(runs),
        total_steps=300,
        learner={"updates_per_step": 0.25},
        evaluator={"camera_sets": ("none",)},
    )
    save_config(cfg, run_dir(runs, "f") / "config.json")
    for updates in (100, 200):
        path = checkpoint_path(run_dir(runs, "f") / "checkpoints", updates)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"not a checkpoint")
    refused = up(runs, "--steps", "600")
    out = refused.stdout + refused.stderr
    assert refused.returncode == 2, out
    assert "--fresh" in out and "none reads" in out, out
    assert list((runs / "f" / "checkpoints").glob("*.corrupt"))  # kept aside, not deleted
    fresh = up(runs, "--steps", "600", "--fresh")
    assert fresh.returncode == 0, fresh.stdout + fresh.stderr
    assert list((runs / "f" / "checkpoints").glob("*.corrupt"))
    assert list((runs / "f" / "checkpoints").glob("*.pt"))  # the new run's


@pytest.mark.timeout(120)
def test_a_learner_that_cannot_listen_ends_up_at_once(tmp_path: Path) -> None:
    """The learner dies before its router is up (its port taken by something that is not
    Zenoh): `up` says why as soon as it has gone, not after LEARNER_START_TIMEOUT_S (120 s)
    of waiting for a router that cannot come."""
    stop = threading.Event()
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        squatter.settimeout(0.2)

        def refuse() -> None:  # accepts and hangs up: a Zenoh client's attempt fails at once
            while not stop.is_set():
                with contextlib.suppress(OSError):
                    squatter.accept()[0].close()

        threading.Thread(target=refuse, daemon=True).start()
        port = squatter.getsockname()[1]
        t0 = time.monotonic()
        try:
            out = up(
                tmp_path / "runs",
                "--preset",
                "smoke",
                "--evaluators",
                "none",
                "--listen",
                f"tcp/127.0.0.1:{port}",
            )
        finally:
            stop.set()
    took = time.monotonic() - t0
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    assert "learner exited at start" in text and "Address already in use" in text, text
    assert took < 60, f"{took:.0f} s"
