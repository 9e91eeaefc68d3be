"""A study's `[requires] max_run_hours` against this machine's measured pace
(experiments/study_pace.py) and `study run A B` taking the first study that fits."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cluster_helpers import cli_here

from experiments import study_pace as study_pace_module
from experiments.study import load_study
from experiments.study_pace import PACE_FILE, fits_here, slowest_method, study_pace

STUDY = """
name = "{name}"
preset = "smoke"
steps = {steps}
seeds = [0]
methods = ["single:cam_a", "mvd"]
learner_threads = 1
[requires]
max_run_hours = 1
[slice]
min_run_s = 600
"""


def study_file(tmp_path: Path, name: str, steps: int) -> Path:
    path = tmp_path / "studies" / f"{name}.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(STUDY.format(name=name, steps=steps))
    return path


def test_the_pace_is_measured_once_per_machine_and_projects_the_run(tmp_path: Path) -> None:
    study = load_study(study_file(tmp_path, "small", 600))
    assert study.max_run_hours == 1.0 and slowest_method(study) == "mvd"
    state = tmp_path / "state"
    first = study_pace(study, state, "v1")
    assert not first.cached and 0.001 < first.s_per_update < 5.0  # a smoke MVD update
    assert first.run_hours == pytest.approx(600 * first.s_per_update / 3600)
    again = study_pace(study, state, "v1")
    assert again.cached and again.s_per_update == first.s_per_update
    cache = json.loads((state / PACE_FILE).read_text())
    assert cache["key"]["method"] == "mvd" and cache["key"]["code_version"] == "v1"
    (state / PACE_FILE).write_text(json.dumps({"key": cache["key"], "s_per_update": 10.0}))
    ok, line = fits_here(study, state, "v1")  # 600 updates at 10 s: 1.7 h > 1 h
    assert not ok and "project 1.7 h" in line and "limit 1 h" in line, line
    assert not study_pace(study, state, "v2").cached  # another code version: measured again


def test_study_run_passes_over_a_study_too_slow_here_and_runs_the_next(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    probes = []

    def measure(cfg: object, work_dir: Path) -> float:  # the probe is the test above's
        probes.append(work_dir.name)
        return 0.01

    monkeypatch.setattr(study_pace_module, "measure_update", measure)
    big = study_file(tmp_path, "big", 10**9)  # 10^9 smoke updates: years
    small = study_file(tmp_path, "small", 600)
    r = cli_here("study", "run", str(big), str(small), "--for", "2s")
    assert r.returncode == 0, r.stderr + r.stdout
    assert "study big: a mvd run's updates project" in r.stderr and "passed over here" in r.stderr
    assert "study small: a mvd run's updates project" in r.stdout and ": it runs" in r.stdout
    assert (tmp_path / "cache" / "mvd-cluster" / "studies" / "small" / "study.json").is_file()
    r = cli_here("study", "run", str(big), "--for", "2s")  # the cached pace: no probe
    assert r.returncode == 2 and "no study given fits this machine's pace" in r.stderr, r.stderr
    assert "cached" in r.stderr and probes == ["big", "small"]
