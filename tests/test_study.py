"""Learning studies (issue 14): the study file, the schedule, resume/refuse, the lost-state rule,
the report, and a real smoke study advanced in two slices."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import io
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TypedDict

import pytest
from cluster_helpers import EXE, cli_here
from rich.console import Console

from experiments.records import RunRecord
from experiments.study import (
    BACKFILL_MARGIN,
    Entry,
    Projection,
    RunView,
    Study,
    decide_extension,
    entries,
    extension_due,
    extension_inputs,
    load_study,
    next_runs,
    own_success,
    parse_duration,
    plan,
    project,
    resume_action,
    run_config,
    still_to_go,
    target_steps,
)
from experiments.study_pace import (
    MeasuredPaces,
    measured_elsewhere,
    pace_of,
    seconds_left_of,
    training_pace,
    where_measured,
)
from experiments.study_report import (
    LEARNING_FIGURE,
    RETURN_FIGURE,
    TRAINING_COLUMN,
    _demo_markdown,
    _pace,
    claims_markers,
    demo_candidates,
    learning_data,
    repeated_episodes,
    replace_claims,
    return_data,
    success_table,
    thin_csv,
    training_windows,
    write_report,
)
from experiments.study_run import (
    SliceRunner,
    StudyBusyError,
    dry_run_lines,
    nice_prefix,
    run_processes,
    state_lock,
)
from experiments.study_state import (
    StudyState,
    load_state,
    new_state,
    read_steps,
    slice_running,
)
from mvd.analysis.plot import collect
from mvd.config import ConfigError, save_config
from mvd.runlog import EPISODE_COLUMNS, EVAL_COLUMNS, CsvLog

REPO = Path(__file__).resolve().parents[1]
PANDA = REPO / "studies" / "panda-reach-cpu.toml"
P = "panda-reach"

SMOKE_STUDY = """
preset = "smoke"
steps = {steps}
seeds = [0]
methods = ["mvd", "vib"]
actors = 1
learner_threads = 1
nice = 1  # niced, barely: beside the other test worker a nice-5 run got a third of a core
[held]
vib = "waits for a test"
[eval]
every = 200
episodes = 2
camera_sets = ["all"]
[slice]
stop_margin_s = 6
min_run_s = 5
progress_every_s = 5
"""


def panda() -> Study:
    return load_study(PANDA)


def panda_vib_held(tmp_path: Path) -> Study:
    """The Panda study with its VIB runs held (as it was until issue 20): the schedule rules."""
    text = PANDA.read_text()
    assert "\n[held]\n" in text
    path = tmp_path / PANDA.name
    path.write_text(text.replace("\n[held]\n", '\n[held]\nvib = "waits for a test"\n', 1))
    return load_study(path)


def ids(es: list[Entry]) -> list[str]:
    return [e.run_id for e in es]


# -- the study file ---------------------------------------------------------------------------


def test_the_panda_study_has_the_issue_settings() -> None:
    study = panda()
    cfg = run_config(study, entries(study)[0], runs_dir="x")
    assert (cfg.run_id, cfg.seed, cfg.total_steps) == ("panda-reach-mvd-s0", 0, 30_000)
    assert (cfg.env.task, cfg.env.image_size, cfg.env.render) == ("panda-reach", 84, "paper")
    assert (cfg.agent.method, cfg.agent.batch_size, cfg.agent.threads) == ("mvd", 128, 1)
    assert (cfg.learner.updates_per_step, cfg.learner.init_steps) == (1.0, 1000)
    assert cfg.learner.replay_capacity == 100_000
    ev = cfg.evaluator
    assert (ev.eval_every, ev.eval_episodes, ev.camera_sets) == (2500, 20, ("all", "each"))
    single = run_config(study, entries(study)[1], runs_dir="x")
    assert (single.agent.method, single.env.cameras) == ("single", ("first_person",))
    assert not study.held  # VIB is Hsu et al.'s since issue 20: nothing waits
    assert study.extend is not None and study.extend.steps == 60_000
    assert (study.parallel, study.learner_threads) == (2, 1)


def test_the_gpu_study_is_drq_mvd_against_each_camera_on_cuda() -> None:
    study = load_study(REPO / "studies" / "metaworld-soccer-gpu.toml")
    cfgs = [run_config(study, e, runs_dir="x") for e in entries(study)]
    assert [c.run_id for c in cfgs] == [
        "metaworld-soccer-mvd-s0",
        "metaworld-soccer-single-first_person-s0",
        "metaworld-soccer-single-third_person-s0",
    ]
    for c in cfgs:
        assert (c.agent.base, c.agent.device, c.env.frame_stack, c.env.render) == (
            "drq",
            "cuda",
            3,
            "paper",
        )
        assert (c.agent.batch_size, c.learner.updates_per_step, c.learner.init_steps) == (
            128,
            1.0,
            1000,
        )
    assert cfgs[0].agent.method == "mvd" and study.parallel == 3 and study.actors == 3


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("actors = 1", "actors = 1\nbogus = 1", "unknown key 'bogus'; allowed: name, title"),
        ('"mvd", "vib"', '"mvd", "dreamer"', "methods='dreamer' is invalid: allowed names from"),
        ('vib = "waits', 'sac = "x"\nvib = "waits', "held.sac='x' is invalid: allowed a reason"),
        ("nice = 1", "parallel = 0", "parallel=0 is invalid: allowed an integer >= 1"),
        ("every = 200", "every = -5", "eval.every=-5 is invalid: allowed an integer >= 1"),
        (
            "[slice]",
            '[config.agent]\nbatch_size = "big"\n[slice]',
            "config of run smoke-mvd-s0: agent.batch_size='big' is invalid: allowed an integer",
        ),
        (
            "[slice]",
            '[extend]\nmethods = ["mvd"]\nseed = 7\nbelow = 0.5\nsteps = 900\n[slice]',
            "extend.seed=7 is invalid: allowed one of the study's seeds [0]",
        ),
        ("stop_margin_s = 6", "margin = 3", "unknown key 'slice.margin'; allowed: stop_margin_s"),
    ],
)
def test_bad_study_files_name_the_key_and_what_is_allowed(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    text = SMOKE_STUDY.format(steps=400)
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_study(path)
    assert message in str(e.value) and str(e.value).startswith("bad.toml: ")


def test_cli_bad_study_file_is_one_line_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(SMOKE_STUDY.format(steps=400).replace('"mvd", "vib"', '"mvd", "nope"'))
    out = cli_here("study", "run", str(path), "--for", "10s")
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "methods='nope' is invalid: allowed names from" in out.stderr


def test_study_commands_have_help_and_dry_run_needs_no_duration() -> None:
    out = cli_here("study", "--help")
    assert out.returncode == 0 and "run" in out.stdout and "report" in out.stdout
    dry = cli_here("study", "run", str(PANDA), "--dry-run", "--state-dir", "/nonexistent/state")
    assert dry.returncode == 0, dry.stderr
    # vib s0 comes after the extension of mvd and first_person seed 0 (undecided yet)
    assert f"{P}-vib-s0 -> 30,000 steps: waiting" in dry.stdout
    assert (
        f"next: mvd-cluster up --preset {P} --run {P}-mvd-s0 --seed 0 --steps 30000" in dry.stdout
    )
    no_for = cli_here("study", "run", str(PANDA))
    assert no_for.returncode == 2 and "--for is missing" in no_for.stderr
    why = cli_here("study", "run", str(PANDA), "--for", "1m", "--why", "a reason")
    assert why.returncode == 2 and "--why is given without --restart" in why.stderr


def test_durations() -> None:
    assert [parse_duration(t) for t in ("150m", "20s", "2h", "1h30m", "90", "1.5h")] == [
        9000,
        20,
        7200,
        5400,
        90,
        5400,
    ]
    for bad in ("", "soon", "10x", "-5m", "0s", "m"):
        with pytest.raises(ConfigError, match="--for="):
            parse_duration(bad)


# -- the schedule -----------------------------------------------------------------------------


def test_runs_go_seed_by_seed_in_file_order_and_held_methods_are_skipped(tmp_path: Path) -> None:
    study = panda_vib_held(tmp_path)
    assert study.run_ids()[:5] == [
        f"{P}-mvd-s0",
        f"{P}-single-first_person-s0",
        f"{P}-single-third_person_front-s0",
        f"{P}-vib-s0",
        f"{P}-single-third_person_side-s0",
    ]
    assert study.run_ids()[5:] == [r.replace("-s0", "-s1") for r in study.run_ids()[:5]] + [
        r.replace("-s0", "-s2") for r in study.run_ids()[:5]
    ]
    order: list[str] = []
    views: dict[str, RunView] = {}
    for k in range(4):  # seed 0, one at a time: vib is held, the next run goes on
        if k == 2:  # the extension's inputs (mvd, first_person) are done: not extended
            assert next_runs(study, views, None, (), 1) == []  # nothing before the decision
        (e,) = next_runs(study, views, None if k < 2 else False, (), 1)
        order.append(e.run_id)
        views[e.run_id] = RunView(e.steps, e.steps)
    assert order == [r for r in study.run_ids()[:5] if "vib" not in r]
    statuses = dict((e.run_id, s) for e, s in plan(study, views, None) if not e.extension)
    assert statuses[f"{P}-vib-s0"] == "held" and statuses[f"{P}-vib-s1"] == "held"
    # two at a time: the first two ready runs, never one run twice
    assert ids(next_runs(study, {}, None, (), 2)) == study.run_ids()[:2]
    assert ids(next_runs(study, {}, None, {f"{P}-mvd-s0"}, 1)) == [study.run_ids()[1]]


SOLO_STUDY = """
preset = "panda-reach"
steps = 1_000
seeds = [0]
methods = ["single:first_person", "mvd", "vib", "single:third_person_front"]
parallel = 2
learner_threads = 1
solo = ["mvd"]
"""


def test_a_solo_run_waits_for_the_machine_and_holds_it_alone(tmp_path: Path) -> None:
    path = tmp_path / "solo.toml"
    path.write_text(SOLO_STUDY)
    study = load_study(path)
    fp0, mvd0, vib0, front0 = study.run_ids()
    # the first run starts; mvd (solo) is next: it waits for the machine, vib does not overtake
    assert ids(next_runs(study, {}, None, (), 2)) == [fp0]
    assert next_runs(study, {}, None, {fp0}, 1) == []
    views = {fp0: RunView(1_000, 1_000)}
    assert ids(next_runs(study, views, None, (), 2)) == [mvd0]
    assert next_runs(study, views, None, (), 1) == []  # one slot is not the machine
    assert next_runs(study, views, None, {mvd0}, 1) == []  # nothing beside it
    # a solo run that failed in this slice blocks nothing: the others go on, two at a time
    assert ids(next_runs(study, views, None, (), 2, failed={mvd0})) == [vib0, front0]
    views[mvd0] = RunView(1_000, 1_000)
    assert ids(next_runs(study, views, None, (), 2)) == [vib0, front0]
    # its learner gets both slots' threads, the others one each
    threads = {e.method: run_config(study, e, runs_dir="r").agent.threads for e in entries(study)}
    assert threads == {m: 2 if m == "mvd" else 1 for m in study.methods}


def _solo_study(tmp_path: Path, extra: str = "") -> Study:
    path = tmp_path / "solo.toml"
    path.write_text(SOLO_STUDY + extra)
    return load_study(path)


def test_the_dry_run_beside_a_live_slice_shows_its_runs_running_and_starts_nothing(
    tmp_path: Path,
) -> None:
    """A dry run while a slice holds the state: the slice's runs read "running", the runs a
    solo one holds back say so, and no `next:` command (a second slice would be refused)."""
    study = _solo_study(tmp_path)
    fp0, mvd0, vib0, front0 = study.run_ids()
    state_dir, results = tmp_path / "state", tmp_path / "results"
    state = new_state(study, None)
    state.runs[fp0].finished_at = state.runs[fp0].steps = 1_000  # done
    state.runs[mvd0].status, state.runs[mvd0].steps = "running", 400
    state_dir.mkdir()
    state.save(state_dir)

    def status(lines: list[str], rid: str) -> str:
        return next(line.split(": ", 1)[1] for line in lines if line.startswith(f"  {rid} "))

    idle = dry_run_lines(study, state_dir=state_dir, results_dir=results)  # the slice ended
    assert status(idle, mvd0) == "ready" and status(idle, vib0) == "ready"
    assert any(line.startswith("next: mvd-cluster up ") and mvd0 in line for line in idle)
    with state_lock(state_dir):
        live = dry_run_lines(study, state_dir=state_dir, results_dir=results)
    assert status(live, fp0) == "done" and status(live, mvd0) == "running"
    assert status(live, vib0) == status(live, front0) == f"ready (after {mvd0}, which runs solo)"
    assert not any(line.startswith("next:") for line in live)
    assert f"a slice is running now (`study run`, pid {os.getpid()})" in "\n".join(live)


def test_backfill_starts_a_later_run_only_where_it_ends_before_the_solo_run_could_start(
    tmp_path: Path,
) -> None:
    study = _solo_study(tmp_path, "backfill = true\n")
    fp0, mvd0, vib0, front0 = study.run_ids()
    # fp0 has 600 of its 1,000 steps left at 0.1 steps/s: the solo mvd0 waits 6,000 s
    views = {fp0: RunView(0, 400)}
    hours = {fp0: 6_000.0, vib0: 5_000.0, front0: 4_000.0}

    def left(e: Entry) -> float | None:
        return hours.get(e.run_id)

    # vib0 (5,000 s x 1.25 > 6,000 s) would delay mvd0; front0 (4,000 s x 1.25) fits
    assert BACKFILL_MARGIN == 1.25
    assert ids(next_runs(study, views, None, {fp0}, 1, seconds_left=left)) == [front0]
    hours[front0] = 4_900.0  # 6,125 s: no longer fits
    assert next_runs(study, views, None, {fp0}, 1, seconds_left=left) == []
    hours[front0] = 4_000.0
    # no pace for a run ahead of the solo one, or none for the candidate: nothing starts
    assert next_runs(study, views, None, {fp0}, 1, seconds_left=lambda e: None) == []
    del hours[front0]
    assert next_runs(study, views, None, {fp0}, 1, seconds_left=left) == []
    # without `backfill`, or without projections, the solo run holds its place
    plain = _solo_study(tmp_path)
    hours[front0] = 4_000.0
    assert next_runs(plain, views, None, {fp0}, 1, seconds_left=left) == []
    assert next_runs(study, views, None, {fp0}, 1) == []
    # the machine free: the solo run starts, backfill or not
    done = {fp0: RunView(1_000, 1_000)}
    assert ids(next_runs(study, done, None, (), 2, seconds_left=left)) == [mvd0]


def test_bad_backfill_names_the_allowed_values(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=re.escape("backfill='yes' is invalid: allowed true or false")
    ):
        _solo_study(tmp_path, 'backfill = "yes"\n')


def test_the_projection_plays_the_schedule_forward_and_backfill_fills_the_wait(
    tmp_path: Path,
) -> None:
    """Steps per second: single camera 0.5, vib 0.1, mvd (solo, both threads) 0.2; 1,000-step
    runs, seeds 0 and 1."""
    pace = {"single:first_person": 0.5, "mvd": 0.2, "vib": 0.1, "single:third_person_front": 0.5}
    text = SOLO_STUDY.replace("seeds = [0]\n", "seeds = [0, 1]\n")
    (tmp_path / "p.toml").write_text(text)
    plain = load_study(tmp_path / "p.toml")
    (tmp_path / "b.toml").write_text(text + "backfill = true\n")
    study = load_study(tmp_path / "b.toml")
    views = {plain.run_id("single:first_person", 0): RunView(0, 500)}  # half done

    def span(pr: Projection, method: str, seed: int) -> tuple[float, float]:
        (r,) = [r for r in pr.runs if r.entry.run_id == plain.run_id(method, seed)]
        return r.start_s, r.end_s

    def steps_per_s(e: Entry) -> float:
        return pace[e.method]

    a = project(plain, views, None, steps_per_s)
    # seed 0: fp0 ends at 1,000 s; mvd0 alone 1,000 -> 6,000; then vib0 beside front0
    assert span(a, "single:first_person", 0) == (0, 1_000)
    assert span(a, "mvd", 0) == (1_000, 6_000)
    assert span(a, "vib", 0) == (6_000, 16_000)
    assert span(a, "single:third_person_front", 0) == (6_000, 8_000)
    # seed 1: fp1 takes the core front0 freed; mvd1 waits for vib0; the rest after it
    assert span(a, "single:first_person", 1) == (8_000, 10_000)
    assert span(a, "mvd", 1) == (16_000, 21_000)
    assert span(a, "single:third_person_front", 1) == (21_000, 23_000)
    assert span(a, "vib", 1) == (21_000, 31_000)
    assert a.end_s == 31_000 and not a.unknown and not a.assumed_extension
    b = project(study, views, None, steps_per_s)
    # backfill: from 10,000 s mvd1 waits 6,000 s; front1 (2,000 s x 1.25) fits, vib1 does not
    assert span(b, "single:third_person_front", 1) == (10_000, 12_000)
    assert span(b, "mvd", 1) == span(a, "mvd", 1)  # never delayed
    assert span(b, "vib", 1) == (21_000, 31_000)
    # a run no pace projects stops the projection before it
    c = project(plain, views, None, lambda e: None if e.method == "vib" else pace[e.method])
    assert [e.method for e in c.unknown] == ["vib"] and c.end_s == 6_000


def _trained_run(study: Study, runs: Path, rid: str, rows: list[tuple[int, int, int]]) -> None:
    """A run folder with its config and a progress.csv of (time, env_steps, updates) rows."""
    folder = runs / rid
    folder.mkdir(parents=True)
    (folder / "progress.csv").write_text(
        "time,env_steps,updates\n" + "".join(f"{t},{s},{u}\n" for t, s, u in rows)
    )
    e = next(e for e in entries(study) if e.run_id == rid)
    save_config(run_config(study, e, runs_dir=runs), folder / "config.json")


def test_measured_paces_skip_pauses_and_project_a_run_by_the_runs_like_it(tmp_path: Path) -> None:
    study = _solo_study(tmp_path)
    fp0, mvd0, *_ = study.run_ids()
    # random steps (no updates, fast), then 1,800 s at 0.5 steps/s, a 1-hour pause between
    # slices, then 1,200 s at 0.25 steps/s: 1,200 steps in 3,000 s
    rows = [(t, 10 * t, 0) for t in range(0, 100, 5)]
    rows += [(100 + t, 1_000 + t // 2, 1 + t) for t in range(0, 1_801, 3)]
    rows += [(5_500 + t, 1_900 + t // 4, 2_000 + t) for t in range(0, 1_201, 4)]
    for rid in (fp0, mvd0):
        _trained_run(study, tmp_path / "runs", rid, rows)
    assert training_pace(tmp_path / "runs" / fp0 / "progress.csv") == pytest.approx(
        (900 + 300) / (1_800 + 1_200), rel=0.01
    )
    paces = MeasuredPaces.of(sorted((tmp_path / "runs").iterdir()))
    pace = pace_of(study, paces)
    by = {e.method: pace(e) for e in entries(study)}
    # front0 trains like fp0 (one camera, one thread); vib like no run measured here
    assert (
        by["single:third_person_front"] == by["single:first_person"] == pytest.approx(0.4, rel=0.01)
    )
    assert by["vib"] is None and by["mvd"] == pytest.approx(0.4, rel=0.01)
    left = seconds_left_of(study, paces, {fp0: RunView(0, 600)})
    fp_entry = next(e for e in entries(study) if e.run_id == fp0)
    assert left(fp_entry) == pytest.approx(400 / 0.4, rel=0.01)
    # under 30 min of training: not a pace yet
    short = tmp_path / "short.csv"
    short.write_text("time,env_steps,updates\n0,0,1\n60,60,61\n")
    assert training_pace(short) is None and training_pace(tmp_path / "none.csv") is None


def test_measured_paces_prefer_the_spans_this_cpu_ran(tmp_path: Path) -> None:
    study = _solo_study(tmp_path)
    fp0, mvd0, _vib0, front0 = study.run_ids()
    t0 = 1_800_000_000  # progress.csv's time is seconds since the epoch
    # fp0: 2,000 s at 0.5 steps/s on an "old" CPU, a pause, then 2,000 s at 1 step/s on a "new" one
    rows = [(t0 + t, t // 2, 1 + t) for t in range(0, 2_001, 4)]
    rows += [(t0 + 2_200 + t, 1_000 + t, 2_000 + t) for t in range(0, 2_001, 4)]
    # mvd0 trained on the old CPU only, at 0.25 steps/s
    mvd_rows = [(t0 + t, t // 4, 1 + t) for t in range(0, 2_001, 4)]
    for rid, rs in ((fp0, rows), (mvd0, mvd_rows)):
        _trained_run(study, tmp_path / "runs", rid, rs)

    def iso(t: float) -> str:
        return dt.datetime.fromtimestamp(t, dt.UTC).isoformat()

    slices = [
        {"cpu": "old", "start": iso(t0 - 5), "end": iso(t0 + 2_010), "runs": [fp0, mvd0]},
        {"cpu": "new", "start": iso(t0 + 2_190), "runs": [fp0]},  # still running
    ]
    folders = sorted((tmp_path / "runs").iterdir())
    by_cpu = {c: MeasuredPaces.of(folders, cpu=c, slices=slices) for c in ("old", "new", "zen")}
    es = {e.run_id: e for e in entries(study)}
    fp, front, mvd = es[fp0], es[front0], es[mvd0]
    pace = {c: pace_of(study, p) for c, p in by_cpu.items()}
    # each CPU's own spans: fp0 and the run like it (front0) at that CPU's pace
    assert pace["new"](fp) == pace["new"](front) == pytest.approx(1.0, rel=0.01)
    assert pace["old"](fp) == pace["old"](front) == pytest.approx(0.5, rel=0.01)
    assert pace["old"](mvd) == pytest.approx(0.25, rel=0.01)
    # nothing like mvd0 trained on the new CPU: its old pace, and said so
    assert pace["new"](mvd) == pytest.approx(0.25, rel=0.01)
    assert measured_elsewhere(study, by_cpu["new"], [fp, mvd, front]) == [mvd0]
    assert where_measured(study, by_cpu["new"], [fp, mvd]) == (
        "on this CPU (new; mvd: on other CPUs)"
    )
    assert where_measured(study, by_cpu["old"], [fp, mvd]) == "on this CPU (old)"
    # a CPU no slice ran on: every row counts, and every pace is from elsewhere
    assert pace["zen"](fp) == pytest.approx(3_000 / 4_000, rel=0.01)
    assert where_measured(study, by_cpu["zen"], [fp, mvd]).startswith("on other CPUs than this")
    # without a CPU, as before: all rows, "here"
    plain = MeasuredPaces.of(folders)
    assert pace_of(study, plain)(fp) == pytest.approx(0.75, rel=0.01)
    assert where_measured(study, plain, [fp]) == "here"


@pytest.mark.parametrize(
    ("solo", "message"),
    [
        ('"mvd"', "solo='mvd' is invalid: allowed a list of the study's methods"),
        ('["dqn"]', "solo='dqn' is invalid: allowed the study's methods, each once"),
        ('["mvd", "mvd"]', "solo='mvd' is invalid: allowed the study's methods, each once"),
    ],
)
def test_bad_solo_names_the_allowed_methods(tmp_path: Path, solo: str, message: str) -> None:
    path = tmp_path / "solo.toml"
    path.write_text(SOLO_STUDY.replace('solo = ["mvd"]', f"solo = {solo}"))
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_study(path)


def test_extension_rule_runs_before_any_seed_1_run(tmp_path: Path) -> None:
    study = panda_vib_held(tmp_path)
    seed0 = [r for r in study.run_ids()[:5] if "vib" not in r]
    views = {r: RunView(30_000, 30_000) for r in seed0}
    mvd0, fp0 = f"{P}-mvd-s0", f"{P}-single-first_person-s0"
    # undecided: nothing of seed 1 may start
    assert extension_due(study, views, None)
    assert next_runs(study, views, None, (), 2) == []
    assert not extension_due(study, {mvd0: views[mvd0]}, None)  # first_person not finished
    # neither reached 0.5: both seed-0 runs go on to 60k first, then seed 1
    assert study.extend is not None
    assert decide_extension(study.extend, {mvd0: 0.3, fp0: None}) is True
    assert decide_extension(study.extend, {mvd0: 0.3, fp0: 0.5}) is False
    assert target_steps(study, mvd0, True) == 60_000 and target_steps(study, mvd0, None) == 30_000
    nxt = next_runs(study, views, True, (), 2)
    assert [(e.run_id, e.steps) for e in nxt] == [(mvd0, 60_000), (fp0, 60_000)]
    # an extension run not started yet comes first; seed 1 waits for it
    assert ids(next_runs(study, views, True, {mvd0}, 1)) == [fp0]
    views[mvd0] = RunView(60_000, 60_000)
    assert ids(next_runs(study, views, True, (), 1)) == [fp0]
    # every extension run done or running: a free slot takes seed 1 (no core idles for hours)
    assert ids(next_runs(study, views, True, {fp0}, 1)) == [f"{P}-mvd-s1"]
    statuses = {e.run_id: s for e, s in plan(study, views, True, {fp0})}
    assert statuses[fp0] == "running" and statuses[f"{P}-mvd-s1"] == "ready"
    views[fp0] = RunView(60_000, 60_000)
    assert ids(next_runs(study, views, True, (), 1)) == [f"{P}-mvd-s1"]
    # one of them reached it: no extension, seed 1 goes on
    views = {r: RunView(30_000, 30_000) for r in seed0}
    assert ids(next_runs(study, views, False, (), 1)) == [f"{P}-mvd-s1"]
    assert {s for e, s in plan(study, views, False) if e.extension} == {"skipped"}


def test_a_later_seed_takes_the_extension_decision_without_a_barrier_of_its_own() -> None:
    """The 32 px study: seed 0 decides, seed 1's mvd and first_person runs go to 60k too."""
    as_filed = load_study(REPO / "studies" / "panda-reach-32px.toml")
    assert as_filed.solo == ("mvd",)
    study = dataclasses.replace(as_filed, solo=())  # the extension's rules alone first
    assert study.extend is not None and study.extend.then_seeds == (1,)
    mvd0, fp0 = f"{P}-mvd-s0", f"{P}-single-first_person-s0"
    mvd1, fp1, vib1 = f"{P}-mvd-s1", f"{P}-single-first_person-s1", f"{P}-vib-s1"
    assert study.run_ids()[5:7] == [fp1, mvd1]  # one entry per run; the longer ones extra
    longer = [(e.run_id, e.steps) for e in entries(study) if e.extension]
    assert longer == [(fp0, 60_000), (mvd0, 60_000), (fp1, 60_000), (mvd1, 60_000)]
    assert target_steps(study, fp1, True) == 60_000 and target_steps(study, fp1, False) == 30_000
    base = {r: RunView(30_000, 30_000) for r in study.run_ids()[:5]}
    # while seed 0's longer runs have not all started, seed 1's wait behind them too
    statuses = {(e.run_id, e.steps): s for e, s in plan(study, base, True)}
    assert statuses[(fp1, 60_000)] == statuses[(mvd1, 60_000)] == "waiting"
    # seed 0's extension runs done or running open the barrier: seed 1's are behind it, and
    # go straight to the longer budget
    views = base | {fp0: RunView(60_000, 60_000)}
    nxt = next_runs(study, views, True, {mvd0}, 1)
    assert [(e.run_id, e.steps) for e in nxt] == [(fp1, 60_000)]
    # as filed, mvd runs alone: seed 1's first_person waits for mvd s0, mvd s1 for it
    assert next_runs(as_filed, views, True, {mvd0}, 1) == []
    done0 = views | {mvd0: RunView(60_000, 60_000)}
    assert [(e.run_id, e.steps) for e in next_runs(as_filed, done0, True, (), 2)] == [(fp1, 60_000)]
    assert next_runs(as_filed, done0, True, {fp1}, 1) == []
    # ... but with its end projected, the free core takes a later run that ends before it
    # (backfill): seed 1's front camera run (5 h x 1.25 in 10 h), not vib s1 (10 h)
    assert as_filed.backfill
    front1 = f"{P}-single-third_person_front-s1"
    hours = {fp1: 10.0, vib1: 10.0, front1: 5.0, f"{P}-single-third_person_side-s1": 5.0}
    nxt = next_runs(as_filed, done0, True, {fp1}, 1, (), lambda e: hours[e.run_id] * 3600)
    assert ids(nxt) == [front1]
    done0 |= {fp1: RunView(60_000, 60_000)}
    nxt = next_runs(as_filed, done0, True, (), 2)
    assert [(e.run_id, e.steps) for e in nxt] == [(mvd1, 60_000)]
    # seed 1's first_person done at 30k: it goes on to 60k before vib s1 starts
    views |= {fp1: RunView(30_000, 30_000)}
    nxt = next_runs(study, views, True, {mvd0, mvd1}, 1)
    assert [(e.run_id, e.steps) for e in nxt] == [(fp1, 60_000)]
    views |= {fp1: RunView(60_000, 60_000)}
    assert ids(next_runs(study, views, True, {mvd0, mvd1}, 1)) == [vib1]
    # what is left counts each run once, at its longest budget
    left = [(e.run_id, e.steps) for e in still_to_go(study, base, True)]
    assert left[:4] == [(fp0, 60_000), (mvd0, 60_000), (fp1, 60_000), (mvd1, 60_000)]
    assert len(left) == 7
    assert left[4] == (vib1, 30_000)
    assert [e.steps for e in still_to_go(study, base, False)] == [30_000] * 5
    # not extended: seed 1's longer runs are skipped like seed 0's
    skipped = [(e.seed, s) for e, s in plan(study, base, False) if e.extension]
    assert skipped == [(0, "skipped"), (0, "skipped"), (1, "skipped"), (1, "skipped")]
    assert ids(next_runs(study, base, False, (), 2)) == [fp1, mvd1]


@pytest.mark.parametrize(
    ("then_seeds", "why"),
    [("[0]", "seeds after extend.seed"), ("[1, 1]", "each once"), ("[5]", "[1]"), ("1", "list")],
)
def test_bad_then_seeds_name_the_allowed_values(tmp_path: Path, then_seeds: str, why: str) -> None:
    path = tmp_path / "then.toml"
    text = EXTENDED_STUDY.format(steps=600).replace("seeds = [0]", "seeds = [0, 1]")
    path.write_text(text + f"then_seeds = {then_seeds}\n")
    with pytest.raises(ConfigError, match=r"extend\.then_seeds=.*is invalid: allowed") as e:
        load_study(path)
    assert why in str(e.value)


class _Window(TypedDict):
    up_to: int
    eval_every: int


def test_own_success_reads_the_budget_evaluation_of_the_own_cameras() -> None:
    def row(step: int, cams: str, success: float, fail: str = "") -> dict[str, str]:
        return {
            "env_step": str(step),
            "camera_set": cams,
            "success_rate": str(success),
            "fail_schedule": fail,
        }

    rows = [
        row(27_500, "all", 0.6),
        row(30_000, "all", 0.2),
        row(30_000, "all", 0.4),
        row(30_000, "first_person", 0.9),
        row(30_000, "all", 1.0, "first_person@5"),
        row(35_000, "all", 1.0),  # past the budget's evaluation (an extended run)
        row(30_000, "first_person", math.nan),  # an evaluation that measured nothing
        row(30_000, "third_person_front", math.nan),
        {"env_step": "", "camera_set": "all", "success_rate": "1.0", "fail_schedule": ""},
    ]
    kw: _Window = {"up_to": 30_000, "eval_every": 2500}
    assert own_success(rows, "all", **kw) == pytest.approx(0.3)
    assert own_success(rows, "all", measure="best", **kw) == 0.6
    assert own_success(rows, "first_person", **kw) == 0.9  # the NaN row does not poison it
    assert own_success(rows, "third_person_front", **kw) is None
    assert own_success(rows, "third_person_side", **kw) is None


def test_resume_is_refused_across_a_code_version_change_unless_restarted() -> None:
    def act(**kw: object) -> str:
        base: dict[str, object] = {
            "started": True,
            "trained_under": "a",
            "current": "a",
            "restart": False,
        }
        return resume_action(**{**base, **kw})  # type: ignore[arg-type]

    assert act() == "resume"
    assert act(current="b") == "refuse"
    assert act(current="b", restart=True) == "restart"
    assert act(started=False, current="b") == "start"


def _smoke_study(tmp_path: Path, steps: int = 600, *, quick: bool = False) -> Study:
    """`quick`: for a study that runs processes, not one that learns: a quarter update per env
    step (as `cluster_helpers.QUICK`), an evaluation every 500 steps."""
    text = SMOKE_STUDY.format(steps=steps)
    if quick:
        assert "every = 200" in text
        text = text.replace("every = 200", "every = 500")
        text += "[config.learner]\nupdates_per_step = 0.25\n"
    path = tmp_path / "smoke-study.toml"
    path.write_text(text)
    return load_study(path)


def _fake_started_run(state_dir: Path, study: Study, version: str) -> str:
    rid = study.run_ids()[0]
    folder = state_dir / "runs" / rid
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "checkpoints" / "learner-0000000010.pt").write_bytes(b"")
    (folder / "progress.csv").write_text("time,env_steps\n1,120\n")
    state = new_state(study, None)
    state.runs[rid].code_version = version
    state.runs[rid].steps = 120
    state.save(state_dir)
    return rid


def test_a_code_change_refuses_the_slice_and_restart_starts_the_run_over(tmp_path: Path) -> None:
    study = _smoke_study(tmp_path)
    state_dir = tmp_path / "state"
    rid = _fake_started_run(state_dir, study, version="old000000000")
    out = cli_here(
        "study",
        "run",
        str(study.path),
        "--for",
        "30s",
        "--state-dir",
        str(state_dir),
        "--results-dir",
        str(tmp_path / "results"),
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stdout + out.stderr
    assert f"refusing to resume {rid} (trained under old000000000)" in out.stderr
    assert "--restart" in out.stderr and not (state_dir / "logs").exists()  # nothing started

    def runner(restart: tuple[str, ...] = (), why: str = "") -> SliceRunner:
        return SliceRunner(
            study,
            state_dir=state_dir,
            results_dir=tmp_path / "results",
            for_s=30,
            restart=restart,
            why=why,
            code_version=lambda: "new000000000",
        )

    with pytest.raises(ConfigError, match="refusing to resume"):
        runner().prepare()
    with pytest.raises(ConfigError, match="--restart='nope' is invalid: allowed one of"):
        runner(restart=("nope",)).prepare()
    state = runner(restart=(rid,), why="the update changed").prepare()
    rec = state.runs[rid]
    assert (rec.steps, rec.code_version, rec.slices) == (0, None, [])
    assert rec.restarts[0]["why"] == "--restart: the update changed"
    assert rec.restarts[0]["steps"] == 120 and rec.restarts[0]["code_version"] == "old000000000"
    assert not (state_dir / "runs" / rid).exists()
    assert (Path(rec.restarts[0]["moved_to"]) / "checkpoints" / "learner-0000000010.pt").exists()


def test_one_slice_at_a_time_per_state_directory(tmp_path: Path) -> None:
    study = _smoke_study(tmp_path)
    runner = SliceRunner(
        study,
        state_dir=tmp_path / "state",
        results_dir=tmp_path / "r",
        for_s=5,
        code_version=lambda: "v",
    )
    with state_lock(tmp_path / "state"), pytest.raises(StudyBusyError, match="holds"):
        runner.run()


def test_a_lost_state_keeps_finished_runs_and_restarts_unfinished_ones(tmp_path: Path) -> None:
    study = load_study(PANDA)
    snap = new_state(study, None)
    mvd0, fp0 = study.run_ids()[:2]
    snap.runs[mvd0] = RunRecord(
        mvd0,
        "mvd",
        0,
        steps=30_000,
        finished_at=30_000,
        code_version="a",
        slices=[{"start": "2026-01-01T00:00:00+00:00", "end": "2026-01-01T09:00:00+00:00"}],
    )
    snap.runs[fp0] = RunRecord(
        fp0,
        "single:first_person",
        0,
        steps=12_000,
        code_version="a",
        slices=[{"start": "2026-01-02T00:00:00+00:00", "end": "2026-01-02T04:00:00+00:00"}],
    )
    snap.slices = [{"start": "2026-01-01T00:00:00+00:00", "end": "2026-01-02T04:00:00+00:00"}]
    snap.save(tmp_path)
    assert new_state(study, StudyState(study.name, "x")).events == []  # a report before any run
    state = new_state(study, load_state(tmp_path))
    assert state.runs[mvd0].finished_at == 30_000 and state.runs[mvd0].wall_s == 9 * 3600
    fp = state.runs[fp0]
    assert (fp.steps, fp.code_version, fp.slices) == (0, None, [])
    assert fp.lost[0]["steps"] == 12_000 and fp.lost[0]["wall_s"] == 4 * 3600
    assert "state directory missing" in state.events[-1]["what"]
    assert f"{fp0} (12,000 steps)" in state.events[-1]["what"]
    assert ids(next_runs(study, state.views(), None, (), 1)) == [fp0]


EXTENDED_STUDY = (
    SMOKE_STUDY.replace('"mvd", "vib"', '"mvd", "single:cam_a", "vib"')
    + """
[extend]
methods = ["mvd", "single:cam_a"]
seed = 0
below = 0.5
steps = 900
"""
)


@pytest.mark.parametrize(("mvd", "cam_a", "extend"), [(0.2, 0.0, True), (0.5, 0.0, False)])
def test_the_slice_decides_the_extension_from_the_runs_evaluations(
    tmp_path: Path, mvd: float, cam_a: float, extend: bool
) -> None:
    path = tmp_path / "ext.toml"
    path.write_text(EXTENDED_STUDY.format(steps=600))
    study = load_study(path)
    state_dir = tmp_path / "state"
    state = new_state(study, None)
    for method, cams, success in (("mvd", "all", mvd), ("single:cam_a", "cam_a", cam_a)):
        rid = study.run_id(method, 0)
        state.runs[rid].finished_at = state.runs[rid].steps = 600
        log = CsvLog(state_dir / "runs" / rid / "eval.csv", EVAL_COLUMNS)
        for step, value in ((400, 0.9), (600, success)):  # the last evaluation counts
            log.append({"env_step": step, "camera_set": cams, "success_rate": value})
    state.save(state_dir)
    # 10 s < min_run_s + stop_margin_s: the slice decides but starts nothing (in this process)
    out = cli_here(
        "study",
        "run",
        str(path),
        "--for",
        "10s",
        "--state-dir",
        str(state_dir),
        "--results-dir",
        str(tmp_path / "results"),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    verdict = "extend to 900 steps" if extend else "no extension"
    assert f"smoke-mvd-s0 {mvd:.2f}, smoke-single-cam_a-s0 {cam_a:.2f}: {verdict}" in out.stdout
    ended = "no time left for the next run" if extend else "nothing left to run"
    assert f"slice ended ({ended})" in out.stdout
    saved = load_state(state_dir)
    assert saved is not None and saved.extension is not None
    assert saved.extension["extend"] is extend
    assert saved.runs["smoke-mvd-s0"].target == (900 if extend else 600)
    assert saved.runs["smoke-mvd-s0"].status == ("pending" if extend else "done")
    assert not (state_dir / "logs").exists()


FAKE_UP = """#!{python}
# Stands in for `python -m deploy.cli up ...`: the run reaches its budget at once.
import sys
from pathlib import Path

args = sys.argv[1:]
opt = lambda name: args[args.index(name) + 1]
run, runs, steps = opt("--run"), Path(opt("--runs-dir")), int(opt("--steps"))
cams = opt("--cameras") if "--cameras" in args else "all"
folder = runs / run
(folder / "checkpoints").mkdir(parents=True, exist_ok=True)
(folder / "checkpoints" / f"learner-{{steps:010d}}.pt").write_bytes(b"")
for name, header, row in (
    ("progress.csv", "time,env_steps", f"0,{{steps}}"),
    ("eval.csv", "{eval_header}", f"0,{{steps}},1,{{cams}},2,0,0,0.0,0,,0,x"),
):
    path = folder / name
    new = not path.exists()
    with path.open("a") as f:
        f.write((header + "\\n" if new else "") + row + "\\n")
with (runs.parent / "calls.txt").open("a") as f:
    f.write(f"{{run}} {{steps}}\\n")
"""


def test_a_slice_walks_the_schedule_in_order_with_a_stand_in_for_up(tmp_path: Path) -> None:
    """Held vib skipped, the extension decided from eval.csv and run before seed 1 (every run
    here reaches its budget at once: nothing is trained)."""
    fake = tmp_path / "fake-python"
    fake.write_text(FAKE_UP.format(python=sys.executable, eval_header=",".join(EVAL_COLUMNS)))
    fake.chmod(0o755)
    path = tmp_path / "ext.toml"
    text = EXTENDED_STUDY.format(steps=600).replace("seeds = [0]", "seeds = [0, 1]")
    path.write_text(
        text.replace("stop_margin_s = 6", "stop_margin_s = 1").replace(
            "min_run_s = 5", "min_run_s = 0"
        )
    )
    study = load_study(path)
    out = io.StringIO()
    runner = SliceRunner(
        study,
        state_dir=tmp_path / "state",
        results_dir=tmp_path / "results",
        for_s=60,
        python=str(fake),
        console=Console(file=out),
    )
    assert runner.run() == 0
    calls = (tmp_path / "state" / "calls.txt").read_text().splitlines()
    assert calls == [
        "smoke-mvd-s0 600",
        "smoke-single-cam_a-s0 600",  # seed 0 (vib held)
        "smoke-mvd-s0 900",
        "smoke-single-cam_a-s0 900",  # neither reached 0.5: extended
        "smoke-mvd-s1 600",
        "smoke-single-cam_a-s1 600",  # then seed 1
    ]
    state = load_state(tmp_path / "state")
    assert state is not None and state.extension is not None and state.extension["extend"]
    assert {r: x.status for r, x in state.runs.items()} == {
        "smoke-mvd-s0": "done",
        "smoke-single-cam_a-s0": "done",
        "smoke-vib-s0": "held",
        "smoke-mvd-s1": "done",
        "smoke-single-cam_a-s1": "done",
        "smoke-vib-s1": "held",
    }
    mvd0 = state.runs["smoke-mvd-s0"]
    assert [(s["action"], s["target"], s["outcome"]) for s in mvd0.slices] == [
        ("start", 600, "done"),
        ("resume", 900, "done"),
    ]
    assert (mvd0.finished_at, mvd0.target, state.runs["smoke-mvd-s1"].target) == (900, 900, 600)
    assert state.slices[-1]["ended_by"] == "nothing left to run"
    assert "extension rule: smoke-mvd-s0 0.00, smoke-single-cam_a-s0 0.00: extend" in out.getvalue()


SLOW_UP = """#!{python}
# Stands in for `up`: logs its start, takes the seconds sleep.json gives its run, logs its end.
import json, sys, time
from pathlib import Path

args = sys.argv[1:]
opt = lambda name: args[args.index(name) + 1]
run, runs, steps = opt("--run"), Path(opt("--runs-dir")), int(opt("--steps"))
calls = runs.parent / "calls.txt"
with calls.open("a") as f:
    f.write(f"start {{run}}\\n")
time.sleep(json.loads((runs.parent / "sleep.json").read_text())[run])
folder = runs / run
(folder / "checkpoints").mkdir(parents=True, exist_ok=True)
(folder / "checkpoints" / f"learner-{{steps:010d}}.pt").write_bytes(b"")
(folder / "progress.csv").write_text(f"time,env_steps\\n0,{{steps}}\\n")
with calls.open("a") as f:
    f.write(f"end {{run}}\\n")
"""

BACKFILL_STUDY = """
preset = "smoke"
steps = 600
seeds = [0]
methods = ["single:cam_a", "mvd", "vib"]
actors = 1
parallel = 2
learner_threads = 1
solo = ["mvd"]
backfill = {backfill}
[slice]
stop_margin_s = 1
min_run_s = 0
"""


@pytest.mark.parametrize("backfill", [True, False])
def test_a_slice_backfills_the_core_a_solo_run_leaves_idle(tmp_path: Path, backfill: bool) -> None:
    """The report's copies of earlier runs give the paces: a one-camera run 1 step/s (cam_a's
    600 steps: 600 s, what mvd waits), vib 20 steps/s (30 s x 1.25 fits): vib goes beside
    cam_a, mvd after both; without backfill vib waits behind mvd."""
    fake = tmp_path / "fake-python"
    fake.write_text(SLOW_UP.format(python=sys.executable))
    fake.chmod(0o755)
    path = tmp_path / "bf.toml"
    path.write_text(BACKFILL_STUDY.format(backfill=str(backfill).lower()))
    study = load_study(path)
    cam_a, mvd, vib = study.run_ids()
    state_dir, results = tmp_path / "state", tmp_path / "results"
    for rid, pace in ((cam_a, 1.0), (vib, 20.0)):  # an hour of training each, as measured
        folder = results / "earlier" / f"{rid}-1"
        folder.mkdir(parents=True)
        e = next(e for e in entries(study) if e.run_id == rid)
        save_config(run_config(study, e, runs_dir=results), folder / "config.json")
        rows = "".join(f"{t},{t * pace},{t}\n" for t in range(0, 3_601, 10))
        (folder / "progress.csv").write_text("time,env_steps,updates\n" + rows)
    state_dir.mkdir()
    (state_dir / "sleep.json").write_text(json.dumps({cam_a: 4, vib: 1, mvd: 0.5}))
    out = io.StringIO()
    runner = SliceRunner(
        study,
        state_dir=state_dir,
        results_dir=results,
        for_s=60,
        python=str(fake),
        console=Console(file=out, width=200),
    )
    assert runner.run() == 0
    calls = (state_dir / "calls.txt").read_text().splitlines()
    if backfill:
        # both start at once (in either order as the processes come up); mvd after both
        assert sorted(calls[:2]) == sorted([f"start {cam_a}", f"start {vib}"])
        order = [("end", vib), ("end", cam_a), ("start", mvd), ("end", mvd)]
        assert calls[2:] == [f"{what} {rid}" for what, rid in order]
        assert f"backfill: {vib} is projected to end before the solo run" in out.getvalue()
    else:
        order = [("start", cam_a), ("end", cam_a), ("start", mvd), ("end", mvd)]
        order += [("start", vib), ("end", vib)]
        assert calls == [f"{what} {rid}" for what, rid in order]
        assert "backfill:" not in out.getvalue()
    # the slice's first line says what is left at those paces (mvd has none: it stops there)
    assert f"projected 0.2 h until {mvd}, which no measured pace projects yet" in out.getvalue()


# -- the report -------------------------------------------------------------------------------


def _fake_run(study: Study, state_dir: Path, seed: int, last: int) -> str:
    e = Entry(study.run_id("mvd", seed), "mvd", seed, study.steps)
    folder = state_dir / "runs" / e.run_id
    folder.mkdir(parents=True)
    save_config(run_config(study, e, runs_dir=state_dir / "runs"), folder / "config.json")
    log = CsvLog(folder / "eval.csv", EVAL_COLUMNS)
    for step in range(0, last + 1, 200):
        for cams in ("all", "cam_a", "cam_b"):
            log.append(
                {
                    "env_step": step,
                    "camera_set": cams,
                    "episodes": 2,
                    "success_rate": step / 1000 + seed / 10,
                    "mean_return": 0.0,
                }
            )
    (folder / "progress.csv").write_text(  # critic loss 1 / updates from the first update on
        "time,env_steps,updates,critic_loss\n"
        + "".join(f"{k},{k},{max(0, k - 100)},{1 / max(1, k - 100)}\n" for k in range(3000)),
        encoding="utf-8",
    )
    return e.run_id


def test_a_run_started_over_keeps_its_earlier_attempt_out_of_the_tables(tmp_path: Path) -> None:
    study = _smoke_study(tmp_path)
    state_dir, results = tmp_path / "state", tmp_path / "results"
    rid = _fake_run(study, state_dir, 0, 600)
    new_state(study, None).save(state_dir)
    write_report(study, state_dir=state_dir, results_dir=results)
    assert not (results / "earlier").exists()
    # the run starts over (a new machine): its folder holds a younger trajectory
    shutil.rmtree(state_dir / "runs" / rid)
    _fake_run(study, state_dir, 0, 200)
    progress = state_dir / "runs" / rid / "progress.csv"
    head, *body = progress.read_text().splitlines()
    progress.write_text("\n".join([head, *(f"9{row}" for row in body[:500])]) + "\n")
    for _ in range(2):  # a second report finds the same attempt: nothing more moves
        report = write_report(study, state_dir=state_dir, results_dir=results)
    assert [d.name for d in (results / "earlier").iterdir()] == [f"{rid}-1"]
    old = CsvLog(results / "earlier" / f"{rid}-1" / "eval.csv", EVAL_COLUMNS).read()
    assert max(int(r["env_step"]) for r in old) == 600
    (row,) = report.rows
    assert row.step == 200  # the tables are the new attempt's
    text = (results / "README.md").read_text()
    assert "## Earlier attempts" in text
    assert f"| {rid} | 1 | 2,999 | 600: all cameras 0.60;" in text


def test_training_windows_average_the_first_and_latest_episodes(tmp_path: Path) -> None:
    path = tmp_path / "episodes.csv"
    log = CsvLog(path, EPISODE_COLUMNS)
    for k in range(30):  # returns -30, -29, ..., -1; the last 5 successful
        log.append(
            {
                "env_steps": 1000 + 50 * k,
                "actor": "actor0",
                "episode_id": k,
                "steps": 50,
                "return": k - 30.0,
                "success": int(k >= 25),
            }
        )
    with path.open("a") as f:
        f.write("1,oops,actor0\n")  # a foreign row: skipped, not a crash
    first, last = training_windows(path, window=10)  # type: ignore[misc]
    assert (first.episodes, first.first_step, first.last_step) == (10, 1000, 1450)
    assert first.mean_return == pytest.approx(-25.5) and first.success_rate == 0.0  # -30..-21
    assert (last.episodes, last.first_step, last.last_step) == (10, 2000, 2450)
    assert last.mean_return == pytest.approx(-5.5) and last.success_rate == 0.5  # -10..-1
    assert training_windows(tmp_path / "none.csv") is None
    assert repeated_episodes(path) == (31, 0)  # the foreign row counts, without an id


def test_repeated_episodes_are_counted_per_actor(tmp_path: Path) -> None:
    path = tmp_path / "episodes.csv"
    log = CsvLog(path, EPISODE_COLUMNS)
    for actor, ep in [("actor0", 0), ("actor0", 1), ("actor1", 0), ("actor0", 0), ("actor0", 1)]:
        log.append({"env_steps": 50, "actor": actor, "episode_id": ep, "return": -1.0})
    assert repeated_episodes(path) == (5, 2)  # actor0's 0 and 1 again; actor1's 0 is its own


def test_report_table_is_at_the_last_step_all_runs_reached(tmp_path: Path) -> None:
    study = dataclasses.replace(_smoke_study(tmp_path), seeds=(0, 1))
    state_dir, results = tmp_path / "state", tmp_path / "results"
    r0, r1 = _fake_run(study, state_dir, 0, 600), _fake_run(study, state_dir, 1, 400)
    log = CsvLog(state_dir / "runs" / r0 / "episodes.csv", EPISODE_COLUMNS)
    for k in range(3):
        log.append({"env_steps": 100 * (k + 1), "return": -float(k), "success": k % 2})
    state = new_state(study, None)
    state.runs[r0].slices = [
        {
            "start": "2026-01-01T00:00:00+00:00",
            "commit": "abc1234567890",
            "dirty": True,
            "code_version": "v1",
            "steps_from": 0,
            "steps_to": 600,
            "precision": "float32",
            "end": "2026-01-01T00:10:00+00:00",
        }
    ]
    state.save(state_dir)
    report = write_report(study, state_dir=state_dir, results_dir=results)
    (row,) = report.rows
    assert (row.label, row.seeds, row.step) == ("mvd", (0, 1), 400)
    assert row.values["all"] == pytest.approx((0.45, 0.05))
    assert set(row.values) == {"all", "cam_a", "cam_b"}
    assert report.figure is not None and report.figure.stat().st_size > 10_000
    text = (results / "README.md").read_text()
    assert "| mvd | 0, 1 | 400 | 0.45 ± 0.05 | 0.45 ± 0.05 | 0.45 ± 0.05 |" in text
    # where it stands: 1 env step/s in progress.csv: mvd s0's 600 steps end at 600 s, then
    # mvd s1's (one run at a time) at 1,200 s; each run's latest evaluation
    stands = text.split("## Where it stands")[1].split("## ")[0]
    assert "the last run is projected to end in 0.3 h of this machine" in stands
    assert (
        f"| {r0} | pending | 0 (600) | 600: all cameras 0.60; cam_a 0.60; cam_b 0.60 | 0.2 h |"
        in stands
    )
    assert (
        f"| {r1} | pending | 0 (600) | 400: all cameras 0.50; cam_a 0.50; cam_b 0.50 | 0.3 h |"
        in stands
    )
    claims = text.split("## The paper's claims")[1].split("## ")[0]
    assert (
        "| MVD succeeds on all cameras and on each single camera | mvd | 0, 1 | 400 | "
        "all cameras 0.45 ± 0.05; cam_a 0.45 ± 0.05; cam_b 0.45 ± 0.05 | not yet |"
    ) in claims
    assert "| vib | - | - | no run yet | not yet |" in claims  # held: in the study, no run
    assert "abc1234567 (dirty)" in text and "v1" in text and "10 min" in text
    (runs_row,) = [ln for ln in text.split("## Runs")[1].splitlines() if ln.startswith(f"| {r0} |")]
    assert "| float32 |" in runs_row and "3,600 steps/h" in runs_row  # progress: 1 step/s
    assert "held: waits for a test" in text
    # 3 episodes: both windows are all of them (returns 0, -1, -2; successes 0, 1, 0)
    assert f"| {r0} | 100-300 (3) | -1.00 | 0.33 | 100-300 (3) | -1.00 | 0.33 | 3 (0) |" in text
    assert f"| {r1} |" not in text.split("## Training episodes")[1].split("## ")[0]
    assert (results / "runs" / r0 / "episodes.csv").is_file()
    # the return figure: evaluations per camera set, and the training episodes binned to the
    # evaluation interval (200): episode returns 0 at step 100 | -1, -2 at 200, 300
    assert (results / RETURN_FIGURE).stat().st_size > 10_000 and RETURN_FIGURE in text
    curves = return_data([results / "runs" / r0, results / "runs" / r1]).curves
    training = curves[("smoke", TRAINING_COLUMN, "mvd")]
    assert training.steps.tolist() == [0, 200] and training.mean.tolist() == [0.0, -1.5]
    assert training.seeds == (0,) and ("smoke", "all", "mvd") in curves
    for rid in (r0, r1):
        copied = (results / "runs" / rid / "progress.csv").read_text().splitlines()
        assert len(copied) <= 2001 and copied[-1].startswith("2999,2999,2899,")
        assert (results / "runs" / rid / "eval.csv").is_file()
    # the learner's numbers: bins of eval_every / 5 = 40 env steps, from the first update
    learning = learning_data([results / "runs" / r0])[r0]["critic_loss"]
    assert learning.steps[0] == 80 and learning.steps[-1] == 2960
    assert (results / LEARNING_FIGURE).stat().st_size > 10_000 and LEARNING_FIGURE in text
    (row_text,) = [ln for ln in text.splitlines() if ln.startswith(f"| {r0} | 80 -> 2,960 |")]
    assert (
        "critic loss" in text.split("## The learner's numbers")[1] and " -> 3.47e-04 |" in row_text
    )
    assert load_state(results) is not None  # the copy a new machine continues from
    assert success_table(collect([results / "runs" / r0]), "smoke")[0].step == 600
    shutil.rmtree(state_dir / "runs" / r1)  # seed 1 started over (--restart): its curves go
    third = write_report(study, state_dir=state_dir, results_dir=results)
    assert not (results / "runs" / r1).exists() and third.rows[0].seeds == (0,)
    shutil.rmtree(state_dir)  # a new machine: the report is rebuilt from results/ alone
    again = write_report(study, state_dir=state_dir, results_dir=results)
    assert "no state directory" in again.source and again.rows == third.rows
    assert "abc1234567 (dirty)" in (results / "README.md").read_text()


def _extended_seed_0(tmp_path: Path, extend_more: str = "") -> tuple[Study, StudyState, str]:
    """A two-seed smoke study whose mvd and cam_a runs are extended to 800 (`extend_more`: more
    `[extend]` keys), decided on; seed 0's mvd run finished 800 steps in tmp_path/state."""
    path = tmp_path / "extended.toml"
    text = EXTENDED_STUDY.format(steps=600).replace("seeds = [0]", "seeds = [0, 1]")
    path.write_text(text.replace("steps = 900", "steps = 800") + extend_more)  # eval multiple
    study = load_study(path)
    state_dir = tmp_path / "state"
    r0 = _fake_run(study, state_dir, 0, 800)  # success = step / 1000 (+ 0.1 for seed 1)
    state = new_state(study, None)
    state.extension = {
        "extend": True,
        "successes": {},
        "decided": "x",
        "measure": "last",
        "below": 0.5,
    }
    state.runs[r0].finished_at = state.runs[r0].steps = 800
    state.save(state_dir)
    return study, state, r0


def test_an_extended_run_keeps_its_own_claim_once_another_seed_has_evaluations(
    tmp_path: Path,
) -> None:
    """A claim is judged at the last step all of the method's runs reached: seed 1's, once it
    has evaluations. The extended seed 0's result at the extension's target stays in the table,
    as its own row, judged there."""
    study, state, r0 = _extended_seed_0(tmp_path)
    state_dir, results = tmp_path / "state", tmp_path / "results"
    whole = "| MVD succeeds on all cameras and on each single camera | mvd | 0 | 800 | "
    alone = write_report(study, state_dir=state_dir, results_dir=results).claims
    assert [ln for ln in alone if ln.startswith(whole)] == [
        whole + "all cameras 0.80 ± 0.00; cam_a 0.80 ± 0.00; cam_b 0.80 ± 0.00 | holds |"
    ]
    assert not any("extended to" in ln for ln in alone)  # seed 0 alone: the method's row is it
    _fake_run(study, state_dir, 1, 400)
    both = write_report(study, state_dir=state_dir, results_dir=results).claims
    mvd = [ln for ln in both if "| mvd |" in ln]
    assert mvd == [
        "| MVD succeeds on all cameras and on each single camera | mvd | 0, 1 | 400 | "
        "all cameras 0.45 ± 0.05; cam_a 0.45 ± 0.05; cam_b 0.45 ± 0.05 | not yet |",
        "| MVD succeeds on all cameras and on each single camera (seed 0, extended to 800) | "
        "mvd | 0 | 800 | all cameras 0.80 ± 0.00; cam_a 0.80 ± 0.00; cam_b 0.80 ± 0.00 | holds |",
    ]
    assert mvd[1] in (results / "README.md").read_text()
    state.runs[r0].finished_at = 700  # still training to 800: no verdict for it yet
    state.save(state_dir)
    again = write_report(study, state_dir=state_dir, results_dir=results).claims
    assert [ln.rsplit("|", 2)[1] for ln in again if "| mvd |" in ln] == [" not yet "] * 2


def test_a_claim_measured_on_every_seed_at_the_extension_target_stands_alone(
    tmp_path: Path,
) -> None:
    """With `then_seeds` seed 1 is extended too: its method's row waits for it ("not yet",
    seed 0's own claim below it) and, once both reached the extension's target, the row is
    the claim of both seeds there, with no seed-0 row beside it."""
    study, state, _ = _extended_seed_0(tmp_path, "then_seeds = [1]\n")
    state_dir, results = tmp_path / "state", tmp_path / "results"
    # seed 1 not started: seed 0's verdict, as for a method whose next seed is still to come
    alone = write_report(study, state_dir=state_dir, results_dir=results).claims
    assert [ln.rsplit("|", 2)[1] for ln in alone if "| mvd |" in ln] == [" holds "]
    r1 = _fake_run(study, state_dir, 1, 600)
    state.runs[r1].finished_at = state.runs[r1].steps = 600
    state.save(state_dir)
    verdicts = [
        (ln.split(" | ")[2], ln.split(" | ")[3], ln.rsplit("|", 2)[1].strip())
        for ln in write_report(study, state_dir=state_dir, results_dir=results).claims
        if "| mvd |" in ln
    ]
    assert verdicts == [("0, 1", "600", "not yet"), ("0", "800", "holds")]
    (state_dir / "runs" / r1).rename(tmp_path / "short")
    r1 = _fake_run(study, state_dir, 1, 800)
    state.runs[r1].finished_at = state.runs[r1].steps = 800
    state.save(state_dir)
    both = write_report(study, state_dir=state_dir, results_dir=results).claims
    assert [ln for ln in both if "| mvd |" in ln] == [
        "| MVD succeeds on all cameras and on each single camera | mvd | 0, 1 | 800 | "
        "all cameras 0.85 ± 0.05; cam_a 0.85 ± 0.05; cam_b 0.85 ± 0.05 | holds |"
    ]
    assert "seed 0 and then seed 1: 800" in (results / "README.md").read_text()


def test_a_report_beside_a_running_slice_keeps_its_runs_running(tmp_path: Path) -> None:
    """`study report` takes no lock: while a slice holds it, the slice's "running" stands."""
    study = _smoke_study(tmp_path)
    state_dir, results = tmp_path / "state", tmp_path / "results"
    rid = _fake_run(study, state_dir, 0, 400)
    state = new_state(study, None)
    state.runs[rid].status = "running"
    state.runs[rid].steps = 400
    state.save(state_dir)
    assert not slice_running(state_dir)
    with state_lock(state_dir):
        assert slice_running(state_dir)
        write_report(study, state_dir=state_dir, results_dir=results)
        assert f"| {rid} | running | 400 (600) |" in (results / "README.md").read_text()
    assert not slice_running(state_dir)
    write_report(study, state_dir=state_dir, results_dir=results)
    assert f"| {rid} | stopped | 400 (600) |" in (results / "README.md").read_text()


def test_the_pace_is_the_latest_hour_of_training(tmp_path: Path) -> None:
    """Not the random initial steps (fast: no updates), not across the gap between slices."""
    rec = RunRecord("r", "mvd", 0, steps=2_000, target=30_000)
    path = tmp_path / "progress.csv"
    rows = [(t, t * 10, 0) for t in range(100)]  # 1,000 random steps at 10 steps/s
    # slice 1 trains at 1 step/s; slice 2 (after a 2-day gap) at one step per 4 s for 2 hours
    rows += [(100 + k, 1_000 + k, k + 1) for k in range(600)]
    rows += [(200_000 + 4 * k, 1_600 + k, 601 + k) for k in range(1_800)]
    path.write_text("time,env_steps,updates\n" + "".join(f"{t},{s},{u}\n" for t, s, u in rows))
    rec.steps = 1_600 + 1_799
    assert _pace(rec, path) == f"900 steps/h, ~{(30_000 - rec.steps) / 900:,.0f} h to go"
    path.write_text(
        "time,env_steps,updates\n" + "".join(f"{t},{s},{u}\n" for t, s, u in rows[:700])
    )
    rec.steps = 1_599  # one slice, its last 600 s of training: 1 step/s
    assert _pace(rec, path).startswith("3,600 steps/h, ~8 h to go")
    assert _pace(rec, tmp_path / "missing.csv") == "-"
    rec.finished_at = rec.target
    assert _pace(rec, path) == "-"


def test_thin_csv_keeps_short_files_whole(tmp_path: Path) -> None:
    src, dest = tmp_path / "a.csv", tmp_path / "b.csv"
    src.write_text("h\n1\n2\n3\n")
    assert not thin_csv(src, dest, max_rows=3) and dest.read_text() == src.read_text()
    assert thin_csv(src, dest, max_rows=2) and dest.read_text().splitlines() == ["h", "1", "3"]


# -- a real study on the smoke task -----------------------------------------------------------


def _kill_leftovers(config: Path) -> list[int]:
    left = run_processes(config)
    for pid in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
    return left


def _slice(
    study: Study, tmp_path: Path, for_: str, timeout: float
) -> subprocess.CompletedProcess[str]:
    cmd = [
        str(EXE),
        "study",
        "run",
        str(study.path),
        "--for",
        for_,
        "--state-dir",
        str(tmp_path / "state"),
        "--results-dir",
        str(tmp_path / "results"),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _report(
    study: Study, tmp_path: Path, readme: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """`study report` of the study under tmp_path (state/, results/), into `readme` too."""
    into = ["--readme", str(readme)] if readme is not None else []
    return cli_here(
        "study",
        "report",
        str(study.path),
        "--state-dir",
        str(tmp_path / "state"),
        "--results-dir",
        str(tmp_path / "results"),
        *into,
    )


SMOKE_STEPS = 3000


@pytest.mark.timeout(420)
def test_a_smoke_study_advances_in_two_slices_resumes_and_reports(tmp_path: Path) -> None:
    # A budget the first 15 s slice cannot reach (it trains ~5 s of it: ~1,500 env steps at
    # QUICK's pace on an idle machine), so that the second one resumes a learner. On a loaded
    # machine the SIGINT (9 s into the run) can come before the learner has anything to keep:
    # then no checkpoint, and the next 15 s slice starts the run over (at most 3 tries).
    # Between the slices the machine is lost after a report: the second slice finds no state
    # directory and goes on from the report's carry (experiments/study_carry.py).
    n = SMOKE_STEPS
    study = _smoke_study(tmp_path, steps=n, quick=True)
    study.path.write_text(
        study.path.read_text().replace("actors = 1\n", "actors = 1\ncarry_every = 1\n")
    )
    study = load_study(study.path)
    assert study.carry_every == 1
    rid = study.run_ids()[0]
    run = tmp_path / "state" / "runs" / rid
    try:
        tries = 0
        while tries < 3 and not any((run / "checkpoints").glob("learner-*.pt")):
            tries += 1
            t0 = time.monotonic()
            first = _slice(study, tmp_path, "15s", timeout=90)
            took = time.monotonic() - t0
            assert first.returncode == 0, first.stdout + first.stderr
            assert took < 15 + 20, f"the slice overran: {took:.0f} s"
            assert (
                f"start {rid} at 0 -> {n:,}" in first.stdout
                and "slice ended (deadline)" in first.stdout
            )
            assert not run_processes(run / "config.json")  # every role stopped
        state = json.loads((tmp_path / "state" / "study.json").read_text())
        rec = state["runs"][rid]
        assert rec["status"] in ("stopped", "pending")
        assert [s["outcome"] for s in rec["slices"]] == ["stopped"]  # a restart drops its slices
        assert [r["why"] for r in rec["restarts"]] == ["no checkpoint to resume from"] * (tries - 1)
        assert state["runs"][study.run_ids()[1]]["status"] == "held"
        learner_log = run / "logs" / "learner.log"
        assert any((run / "checkpoints").glob("learner-*.pt")), (
            f"no checkpoint in {tries} slices; the learner said: "
            + (learner_log.read_text()[-3000:] if learner_log.is_file() else "(no log)")
        )
        steps_after_first = read_steps(run)
        assert steps_after_first < SMOKE_STEPS  # the second slice resumes a learner

        # the slice wrote the run's carry from its final checkpoint (0 env steps on a loaded
        # machine: still a carry); the report that follows has nothing newer to write
        carry = json.loads((tmp_path / "results" / "carry" / rid / "carry.json").read_text())
        assert carry["env_steps"] <= steps_after_first
        assert f"{rid}: carry written at {carry['env_steps']:,} env steps" in first.stdout
        carrying = _report(study, tmp_path)
        assert carrying.returncode == 0, carrying.stdout + carrying.stderr
        assert "carry written" not in carrying.stdout
        shutil.rmtree(tmp_path / "state")  # the machine goes

        second = _slice(study, tmp_path, "170s", timeout=240)
        assert second.returncode == 0, second.stdout + second.stderr
        assert f"{rid} goes on from its carry at {carry['env_steps']:,} env steps" in second.stdout
        assert f"resume {rid} at " in second.stdout and f" -> {SMOKE_STEPS:,}" in second.stdout
        assert "slice ended (nothing left to run)" in second.stdout
        learner_said = (run / "logs" / "learner.log").read_text()
        assert "resumed from" in learner_said and "is slim" in learner_said
        state = json.loads((tmp_path / "state" / "study.json").read_text())
        rec = state["runs"][rid]
        assert (rec["status"], rec["finished_at"], rec["steps"]) == ("done", n, n)
        assert rec["carried"][0]["carried"] == carry["env_steps"] and rec["lost"] == []
        assert [s["outcome"] for s in rec["slices"]] == ["stopped", "done"]
        assert [s["action"] for s in rec["slices"]] == ["start", "resume"]
        for s in [*rec["slices"], *state["slices"]]:
            assert len(s["commit"]) == 40 and isinstance(s["dirty"], bool)
            assert len(s["code_version"]) == 12
        assert len(state["slices"]) == tries + 1 and all("end" in s for s in state["slices"])
        # what the learner computed in on this machine (agent.precision 'auto' resolved), and where
        assert {s["precision"] for s in rec["slices"]} <= {"float32", "bfloat16"}
        assert all(s["cpu"] for s in state["slices"])
        steps = [
            int(float(r["env_steps"])) for r in CsvLog(run / "progress.csv", ["env_steps"]).read()
        ]
        assert steps == sorted(steps) and steps[-1] == SMOKE_STEPS  # resumed, not started over

        project_readme = tmp_path / "README.md"
        start, end = claims_markers(study)
        project_readme.write_text(f"# Results\n\n{start}\nold table\n{end}\n\nafter\n")
        report = _report(study, tmp_path, project_readme)
        assert report.returncode == 0, report.stdout + report.stderr
        results = tmp_path / "results"
        assert f"{rid}: finished, its carry removed" in second.stdout  # the slice removed it
        assert not (results / "carry" / rid).exists()
        # the claims table, as the report's, between the README's markers; the rest kept
        written = project_readme.read_text()
        assert "old table" not in written and written.endswith(f"{end}\n\nafter\n")
        table = written.split(start + "\n")[1].split("\n" + end)[0]
        assert table.startswith("| claim | method |") and "| mvd | 0 | " in table
        # then where the study stands: the run done, nothing left to project
        table, stands = table.split("\n\nWhere it stands (")
        assert table in (results / "README.md").read_text()
        assert stands in (results / "README.md").read_text()
        assert f"| {rid} | done | {SMOKE_STEPS:,} ({SMOKE_STEPS:,}) |" in stands
        assert (results / "success.png").stat().st_size > 10_000
        text = (results / "README.md").read_text()
        assert f"| mvd | 0 | {n:,} |" in text and f"| {rid} | done | {n:,} ({n:,}) |" in text
        assert (results / "runs" / rid / "eval.csv").is_file()
    finally:
        assert not _kill_leftovers(run / "config.json")


def test_the_claims_table_goes_between_the_readme_markers_or_the_error_names_them(
    tmp_path: Path,
) -> None:
    study = _smoke_study(tmp_path)
    start, end = claims_markers(study)
    text = f"a\n{start}\nold\n{end}\nb\n"
    assert (
        replace_claims(text, study, ["| x |", "| y |"]) == f"a\n{start}\n| x |\n| y |\n{end}\nb\n"
    )
    for bad in ("no markers\n", f"{end}\n{start}\n", f"{start}\n{start}\n{end}\n"):
        with pytest.raises(ConfigError, match="no place for the claims table"):
            replace_claims(bad, study, [])
    readme_file = tmp_path / "README.md"
    readme_file.write_text("no markers\n")
    results = tmp_path / "results"
    r = _report(study, tmp_path, readme_file)
    assert r.returncode == 2 and "--readme=" in r.stderr and start in r.stderr, r.stderr
    assert readme_file.read_text() == "no markers\n"  # refused before any work
    assert not results.exists()


def test_the_demo_section_names_the_first_run_at_the_bar_on_every_camera_set(
    tmp_path: Path,
) -> None:
    text = SMOKE_STUDY.format(steps=600).replace('["mvd", "vib"]', '["mvd", "single:cam_a"]')
    (tmp_path / "s.toml").write_text(text.replace("vib = ", "mvd = "))
    study = load_study(tmp_path / "s.toml")
    runs = tmp_path / "runs"
    mvd, single = study.run_id("mvd", 0), study.run_id("single:cam_a", 0)
    evals = {
        mvd: [
            (200, "all", 0.9, ""),
            (200, "cam_a", 0.9, ""),
            (200, "cam_b", 0.5, ""),  # worst 0.5
            (400, "all", 0.85, ""),
            (400, "cam_a", 0.75, ""),
            (400, "cam_a", 0.85, ""),  # two rows at a step: their mean, 0.8
            (400, "cam_b", 0.9, ""),
            (400, "all", 0.0, "cam_a@3"),  # a camera failing mid-episode: not the question
            (600, "all", 1.0, ""),  # cam_a and cam_b not evaluated (yet): not a candidate
        ],
        single: [(200, "cam_a", 0.95, ""), (400, "cam_a", 0.7, "")],
    }
    for rid, rows in evals.items():
        log = CsvLog(runs / rid / "eval.csv", EVAL_COLUMNS)
        for step, cams, success, fail in rows:
            log.append(
                {
                    "env_step": step,
                    "camera_set": cams,
                    "success_rate": success,
                    "fail_schedule": fail,
                }
            )
    found = demo_candidates(study, runs)
    assert [(c.run_id, c.env_step, c.worst_set, c.sets) for c in found] == [
        (mvd, 400, "cam_a", 3),
        (single, 200, "cam_a", 1),
    ]
    assert found[0].success == pytest.approx(0.8)
    section = "\n".join(_demo_markdown(found, tmp_path / "state" / "runs"))
    assert f"| {mvd} | 400 | 3 | cam_a | 0.80 | yes |" in section
    assert f"Ship {mvd}: `mvd-cluster export {tmp_path / 'state' / 'runs' / mvd} --out" in section
    below = [dataclasses.replace(c, success=0.5) for c in found]
    assert "None meets the bar yet." in "\n".join(_demo_markdown(below, None))
    # MVD short of the bar: the single-camera run is the one to ship until then
    only_single = [dataclasses.replace(found[0], success=0.5), found[1]]
    assert f"Ship {single}" in "\n".join(_demo_markdown(only_single, None))


def test_an_extension_decided_by_one_run_lets_it_go_on_while_the_others_train(
    tmp_path: Path,
) -> None:
    text = panda_vib_held(tmp_path).path.read_text()
    assert "\n[extend]\n" in text
    path = tmp_path / "decided-by-one.toml"
    path.write_text(
        text.replace("\n[extend]\n", '\n[extend]\ndecide_by = ["single:first_person"]\n')
    )
    study = load_study(path)
    mvd0, fp0 = f"{P}-mvd-s0", f"{P}-single-first_person-s0"
    views = {fp0: RunView(30_000, 30_000), mvd0: RunView(0, 8_000)}  # mvd still training
    assert [e.run_id for e in extension_inputs(study)] == [fp0]
    assert extension_due(study, views, None)
    assert not extension_due(study, {mvd0: views[mvd0]}, None)
    # extended: first_person goes on to 60k beside mvd (seed 1 and vib s0 still wait)
    nxt = next_runs(study, views, True, {mvd0}, 1)
    assert [(e.run_id, e.steps) for e in nxt] == [(fp0, 60_000)]
    assert target_steps(study, mvd0, True) == 60_000
    # not extended: the study goes on as the budget says
    assert ids(next_runs(study, views, False, {mvd0}, 1)) == [f"{P}-single-third_person_front-s0"]
    path.write_text(text.replace("\n[extend]\n", '\n[extend]\ndecide_by = ["vib"]\n'))
    with pytest.raises(ConfigError, match=r"extend\.decide_by='vib' is invalid"):
        load_study(path)


def test_a_run_gets_the_studys_nice_not_the_sum_with_the_runners() -> None:
    assert nice_prefix(10, 0) == ["nice", "-n", "10"]
    assert nice_prefix(10, 4) == ["nice", "-n", "6"]
    assert nice_prefix(10, 10) == [] and nice_prefix(10, 15) == []
