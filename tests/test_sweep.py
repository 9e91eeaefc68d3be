"""The sweep: methods onto config fields, commands, resumability, and a real two-run sweep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cluster_helpers import cli_here

from experiments.launch import METHODS
from experiments.records import RunRecord
from experiments.sweep import DONE, command, finished, grid, set_aside_partial
from mvd.config import ConfigError
from mvd.runlog import PROGRESS_COLUMNS, CsvLog, write_json

EXE = Path(sys.executable).with_name("mvd-cluster")
TINY = [
    "--set",
    "learner.init_steps=50",
    "--set",
    "evaluator.eval_every=50",
    "--set",
    "evaluator.eval_episodes=1",
]


def test_methods_map_onto_config_fields() -> None:
    runs = grid(["panda-reach"], [*METHODS, "single:each"], 2, steps=1000, sets=["agent.lr=3e-4"])
    by_id = {r.run_id: r.cfg for r in runs}
    assert len(runs) == 2 * (len(METHODS) + 3)
    mvd = by_id["panda-reach-mvd-s1"]
    assert (mvd.agent.method, mvd.seed, mvd.total_steps, mvd.agent.lr) == ("mvd", 1, 1000, 3e-4)
    assert mvd.env.cameras == () and mvd.run_id == "panda-reach-mvd-s1"
    assert by_id["panda-reach-mvd-reference-s0"].agent.mvd.variant == "reference"
    assert by_id["panda-reach-mvd-bilinear-s0"].agent.mvd.similarity == "bilinear"
    assert by_id["panda-reach-mvd-no_shared_neg-s0"].agent.mvd.shared_negatives is False
    assert by_id["panda-reach-mvd-no_private_neg-s0"].agent.mvd.private_negatives is False
    for m in ("vib", "randomised", "mvd_shared_only"):
        assert by_id[f"panda-reach-{m}-s0"].agent.method == m
    single = by_id["panda-reach-single-third_person_side-s0"]
    assert single.agent.method == "single" and single.env.cameras == ("third_person_side",)


def test_unknown_names_are_config_errors_naming_the_allowed_ones() -> None:
    with pytest.raises(ConfigError, match=r"--methods='dreamer'.*mvd:bilinear"):
        grid(["smoke"], ["dreamer"], 1)
    with pytest.raises(ConfigError, match=r"--tasks='atari'.*panda-reach"):
        grid(["atari"], ["mvd"], 1)
    with pytest.raises(ConfigError, match=r"single:first_person.*cam_a"):
        grid(["smoke"], ["single:first_person"], 1)
    # a camera of another task of the sweep is skipped for this one
    assert [r.run_id for r in grid(["smoke", "panda-reach"], ["single:cam_a"], 1)] == [
        "smoke-single-cam_a-s0"
    ]


def test_commands_resolve_to_the_planned_config() -> None:
    (run,) = grid(["smoke"], ["mvd:no_private_neg"], 1, steps=300, sets=["agent.lr=1e-4"])
    up = command(run, serial=False, slot=1, parallel=2)
    assert up[:4] == [sys.executable, "-m", "deploy.cli", "up"]
    # every `up` takes a free port of its own (issue 16: no fixed 7447 + slot)
    assert "--no-live" in up and "--listen" not in up
    serial = command(run, serial=True)
    assert serial[3] == "serial" and "--no-live" not in serial
    assert "--new" in serial  # the sweep set the partial folder aside already
    joined = " ".join(serial)
    for part in (
        "--run smoke-mvd-no_private_neg-s0",
        "--steps 300",
        "--method mvd",
        "--set agent.lr=1e-4",
        "--set agent.mvd.private_negatives=false",
    ):
        assert part in joined


def test_finished_reads_the_marker_or_progress(tmp_path: Path) -> None:
    assert finished(tmp_path, 100) is None
    log = CsvLog(tmp_path / "progress.csv", PROGRESS_COLUMNS)
    log.append({"env_steps": 90})
    assert finished(tmp_path, 100) is None
    log.append({"env_steps": 100})
    assert "progress.csv" in (finished(tmp_path, 100) or "")
    write_json(tmp_path / DONE, {"total_steps": 500})
    assert "DONE" in (finished(tmp_path, 400) or "")
    assert finished(tmp_path, 1000) is None  # a larger budget resumes the run


def test_unfinished_serial_runs_are_set_aside(tmp_path: Path) -> None:
    run = tmp_path / "smoke-mvd-s0"
    run.mkdir()
    assert set_aside_partial(run, tmp_path) is None  # nothing logged yet: left in place
    CsvLog(run / "progress.csv", PROGRESS_COLUMNS).append({"env_steps": 10})
    aside = set_aside_partial(run, tmp_path)
    assert aside is not None and aside.parent == tmp_path / "partial"
    assert (aside / "progress.csv").exists() and not run.exists()


def sweep(root: Path, *, here: bool = False) -> subprocess.CompletedProcess[str]:
    """The smoke sweep; `here`: in this process (only when it starts no run)."""
    args = [
        "--serial",
        "--tasks",
        "smoke",
        "--methods",
        "mvd,single:cam_a",
        "--seeds",
        "1",
        "--steps",
        "150",
        *TINY,
        "--runs-dir",
        str(root),
    ]
    if here:
        return cli_here("sweep", *args)
    return subprocess.run([str(EXE), "sweep", *args], capture_output=True, text=True, timeout=150)


def test_a_smoke_sweep_runs_then_skips_finished_runs(tmp_path: Path) -> None:
    ids = ["smoke-mvd-s0", "smoke-single-cam_a-s0"]
    first = sweep(tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert [(r["run_id"], r["status"]) for r in summary["runs"]] == [(i, "done") for i in ids]
    for r in summary["runs"]:  # one slice each: the `up` that ran it to its target
        (one,) = r["slices"]
        assert (one["exit"], one["outcome"], r["target"]) == (0, "done", 150)
        assert r["steps"] >= 150  # the last chunk may go past the target
        assert RunRecord(**r).wall_s > 0 and Path(one["log"]).is_file()
    assert (tmp_path / "figures" / "sweep.png").stat().st_size > 1000
    files = [tmp_path / i / name for i in ids for name in ("eval.csv", "progress.csv", DONE)]
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files}
    config = json.loads((tmp_path / ids[1] / "config.json").read_text())
    assert config["agent"]["method"] == "single" and config["env"]["cameras"] == ["cam_a"]
    assert config["learner"]["init_steps"] == 50 and config["total_steps"] == 150

    second = sweep(tmp_path, here=True)  # every run finished: nothing starts
    assert second.returncode == 0, second.stdout + second.stderr
    for i in ids:
        assert f"skip {i}: finished" in second.stdout
    assert "start " not in second.stdout
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["status"] for r in summary["runs"]] == ["skipped", "skipped"]
    assert {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files} == before
    # every invocation keeps its record (issue 16: the second no longer overwrites the first)
    records = sorted((tmp_path / "sweeps").glob("sweep-*.json"))
    statuses = [[r["status"] for r in json.loads(p.read_text())["runs"]] for p in records]
    assert statuses == [["done", "done"], ["skipped", "skipped"]]


def test_cli_bad_method_exits_2() -> None:
    out = cli_here("sweep", "--methods", "mvd,bogus", "--tasks", "smoke")
    assert out.returncode == 2 and "--methods='bogus'" in out.stderr and "single:" in out.stderr
