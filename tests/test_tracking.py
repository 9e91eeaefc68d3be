"""Weights & Biases beside TensorBoard (`logging.wandb`, issue 32): a real serial run logs to a
real wandb in offline mode (no network) every scalar TensorBoard gets, under the same names."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from cluster_helpers import EXE

from mvd.config import ConfigError, preset

wandb = pytest.importorskip("wandb", reason="the tracking extra is not installed")


def test_a_run_logs_every_tensorboard_scalar_to_wandb_too(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = {
        **os.environ,
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "WANDB_DIR": str(tmp_path),
        "WANDB_CONFIG_DIR": str(tmp_path / "cfg"),
    }
    r = subprocess.run(
        [
            str(EXE),
            "serial",
            "--preset",
            "smoke",
            "--steps",
            "300",
            "--run",
            "w",
            "--runs-dir",
            str(tmp_path / "runs"),
            "--set",
            "logging.wandb=true",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "serial run w: 300 env steps" in r.stderr  # its cost, said before it starts
    folder = tmp_path / "runs" / "w"
    logs = list((folder / "wandb").glob("offline-run-*-w/run-w.wandb"))
    assert len(logs) == 1, list((folder / "wandb").rglob("*"))  # its W&B id is the run id
    ea = EventAccumulator(str(folder / "tb"))
    ea.Reload()
    tags = ea.Tags()["scalars"]
    assert any(t.startswith("eval/") for t in tags) and any(t.startswith("charts/") for t in tags)
    blob = logs[0].read_bytes()  # W&B's record log keeps each key as its UTF-8 bytes
    assert [t for t in tags if t.encode() not in blob] == []
    assert b"env_step" in blob  # the x-axis every metric is logged against


def test_wandb_that_cannot_start_leaves_tensorboard_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    import learner.worker as worker

    def refuse(*_a: object, **_k: object) -> None:
        raise RuntimeError("no API key")

    monkeypatch.setattr(worker, "WandbScalars", refuse)
    cfg = preset("smoke", logging={"wandb": True})
    assert worker.wandb_mirror(cfg, Path("unused")) is None
    assert worker.wandb_mirror(preset("smoke"), Path("unused")) is None  # off: not even tried


def test_the_logging_section_names_its_fields_and_values() -> None:
    with pytest.raises(ConfigError, match=r"logging\.wandb_mode"):
        preset("smoke", logging={"wandb_mode": "sometimes"})
    with pytest.raises(ConfigError, match=r"logging\.wandb_project"):
        preset("smoke", logging={"wandb_project": "a/b"})
