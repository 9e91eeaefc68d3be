"""Run names protect their runs (issue 16), without a cluster: the run folder's lock, resume
checks, joining by name, the supervisor's screen for logs, the learner's episode columns.

A few tests run the console script, but every one of them exits before any process starts."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cluster_helpers import cli_here
from rich.console import Console

from deploy import runs as r
from deploy.supervisor import Supervisor
from learner.worker import TrainingEpisodes
from mvd.checkpoint import save_checkpoint
from mvd.config import ConfigError, RunConfig, preset, save_config
from mvd.runlog import PROGRESS_COLUMNS, CsvLog, WindowRate
from protocol.messages import EvalResult, Progress, TransitionChunk

EXE = Path(sys.executable).with_name("mvd-cluster")


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    """The console script in a subprocess (the lock test: the lock's holder is this process)."""
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=60)


def one_line_exit_2(out: subprocess.CompletedProcess[str]) -> str:
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    return lines[0]


def smoke_run(runs: Path, run: str = "a", *, steps: int = 300, done: int | None = None) -> Path:
    """A smoke run folder as `up` leaves it: config.json, a progress row and, with `done`, a
    checkpoint at `done` env steps."""
    cfg = preset("smoke", run_id=run, runs_dir=str(runs), total_steps=steps)
    folder = runs / run
    (folder / "checkpoints").mkdir(parents=True)
    save_config(cfg, folder / "config.json")
    if done is not None:
        state = {
            "counters": {"env_steps": done, "updates": done - 50, "policy_version": 3},
        }
        replay = {"frames_0": np.zeros((2, 3), np.uint8)}
        save_checkpoint(folder / "checkpoints", done - 50, state, keep=1, replay=replay)
        CsvLog(folder / "progress.csv", PROGRESS_COLUMNS).append(
            {"env_steps": done, "replay_size": done}
        )
    return folder


# -- the lock ----------------------------------------------------------------------------------


def test_a_live_run_cannot_be_started_twice(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path)
    with r.hold(folder, "a"):
        assert r.holder(folder) is not None
        with pytest.raises(r.RunBusyError, match="run a is live"), r.hold(folder, "a"):
            pass
        # the console script: one line, exit 2, before anything starts
        line = one_line_exit_2(cli("up", "--run", "a", "--runs-dir", str(tmp_path)))
        assert "run a is live" in line and "holds its lock" in line
        line = one_line_exit_2(cli("serial", "--run", "a", "--runs-dir", str(tmp_path)))
        assert "run a is live" in line
    assert r.holder(folder) is None  # released with its holder


# -- resume ------------------------------------------------------------------------------------


def test_options_or_a_preset_that_contradict_the_run_are_refused(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path)
    named = {"run": "a", "runs_dir": str(tmp_path)}
    with pytest.raises(ConfigError, match=r"env.task is 'smoke' in the run, 'panda-reach'"):
        r.resume_config(folder, "panda-reach", None, None, **named)
    with pytest.raises(ConfigError, match=r"agent.method is 'mvd' in the run, 'single'"):
        r.resume_config(folder, None, None, None, method="single", cameras="cam_a", **named)
    with pytest.raises(ConfigError, match=r"--set agent.lr"):
        r.resume_config(folder, None, None, ["agent.lr=0.5"], **named)
    # the same preset, a larger budget, another port: a resume
    cfg = r.resume_config(folder, "smoke", None, None, steps=900, listen="tcp/127.0.0.1:1", **named)
    assert cfg.total_steps == 900 and cfg.network.listen == ("tcp/127.0.0.1:1",)
    line = one_line_exit_2(
        cli_here("up", "--run", "a", "--runs-dir", str(tmp_path), "--preset", "panda-reach")
    )
    assert "--preset panda-reach contradicts run a's saved config: env.task" in line
    saved = RunConfig.from_dict(__import__("json").loads((folder / "config.json").read_text()))
    assert saved.env.task == "smoke"  # untouched (issue 16: --preset used to overwrite it)


def test_a_finished_run_needs_a_larger_budget(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path, steps=300, done=310)
    point = r.resume_point(folder)
    assert point is not None and (point.env_steps, point.updates, point.replay) == (310, 260, 310)
    assert point.line("a") == (
        "resuming run a from checkpoint 260 at 310 steps; replay 310 transitions"
    )
    line = one_line_exit_2(cli_here("up", "--run", "a", "--runs-dir", str(tmp_path)))
    assert line == (
        "error: run a is finished: 310 env steps of a budget of 300; pass --steps above 310 to "
        "train on, or --new to start over"
    )


def test_serial_on_an_existing_run_is_refused_unless_new(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path, done=310)
    line = one_line_exit_2(cli_here("serial", "--run", "a", "--runs-dir", str(tmp_path)))
    assert "serial runs do not resume" in line and "--new" in line
    assert len(CsvLog(folder / "progress.csv", PROGRESS_COLUMNS).read()) == 1  # nothing added


def test_impossible_up_options_exit_2_naming_the_field(tmp_path: Path) -> None:
    line = one_line_exit_2(
        cli_here(
            "up", "--preset", "smoke", "--actors", "0", "--run", "z", "--runs-dir", str(tmp_path)
        )
    )
    assert "--actors (actor.num_actors)=0 is invalid: allowed an integer in [1, 256]" in line
    assert not (tmp_path / "z").exists()  # nothing created for a refused run


def test_a_fail_schedule_that_fails_nothing_in_the_set_is_refused(tmp_path: Path) -> None:
    smoke_run(tmp_path)
    args = ("evaluate", "--run", "a", "--runs-dir", str(tmp_path), "--cameras", "cam_b")
    line = one_line_exit_2(cli_here(*args, "--fail", "cam_b@5"))
    assert "no camera of the set ever stops" in line and "mvd/failures.py" in line
    up = ("up", "--preset", "smoke", "--run", "z", "--runs-dir", str(tmp_path))
    line = one_line_exit_2(
        cli_here(*up, "--method", "single", "--cameras", "cam_b", "--fail", "cam_b@5")
    )
    assert "no camera of the set ever stops" in line
    assert not (tmp_path / "z").exists()


def test_new_moves_the_old_folder_aside(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path, done=310)
    # a refused --new moves nothing
    one_line_exit_2(
        cli_here("up", "--run", "a", "--runs-dir", str(tmp_path), "--new", "--actors", "0")
    )
    assert (folder / "config.json").is_file() and not (tmp_path / r.REPLACED).exists()
    aside = r.replace_aside(folder)
    assert aside.parent == tmp_path / r.REPLACED and (aside / "config.json").is_file()
    assert not folder.exists()


# -- joining by name ---------------------------------------------------------------------------


def test_joining_takes_the_runs_config_and_endpoints(tmp_path: Path) -> None:
    folder = smoke_run(tmp_path)
    cfg = RunConfig.from_dict(__import__("json").loads((folder / "config.json").read_text()))
    r.write_endpoints(folder, cfg)
    joined = r.join_config(str(tmp_path), "a", None, None, None, eval_episodes=2)
    assert joined.env.task == "smoke" and joined.evaluator.eval_episodes == 2  # no preset
    assert joined.network.connect == cfg.network.listen
    over = r.join_config(str(tmp_path), "a", None, None, None, connect="tcp/10.0.0.1:7447")
    assert over.network.connect == ("tcp/10.0.0.1:7447",)
    with pytest.raises(ConfigError, match="no run folder here"):
        r.join_config(str(tmp_path), "elsewhere", None, None, None)
    assert r.join_config(str(tmp_path), "elsewhere", "smoke", None, None).run_id == "elsewhere"


def test_a_joined_evaluate_of_a_run_that_is_not_running_says_so(tmp_path: Path) -> None:
    smoke_run(tmp_path)
    out = cli_here("evaluate", "--run", "a", "--runs-dir", str(tmp_path), "--eval-episodes", "1")
    assert out.returncode == 1 and "run a is not running" in out.stderr, out.stderr
    out = cli_here("status", "--run", "a", "--runs-dir", str(tmp_path))
    assert out.returncode == 0 and "run a is not running" in out.stdout, out.stdout + out.stderr


def test_free_listen_ports_differ() -> None:
    a, b = r.free_listen(), r.free_listen()
    assert a.startswith("tcp/127.0.0.1:") and a != b
    assert not r.listen_given(None, ["agent.lr=1"], None)
    assert r.listen_given(None, ["network.listen=tcp/127.0.0.1:9"], None)


def test_connection_errors_are_one_line_without_rust_paths() -> None:
    e = RuntimeError(
        "cannot open a zenoh client session (listen [], connect ['tcp/127.0.0.1:1'], config "
        "None): Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at /root/.cargo/git/x/"
        "zenoh/src/net/runtime/orchestrator.rs:447."
    )
    line = r.connection_error(e, ["tcp/127.0.0.1:1"], "a")
    assert "\n" not in line and ".rs" not in line
    assert line.startswith("cannot reach tcp/127.0.0.1:1 (Unable to connect")
    assert "mvd-cluster status --run a" in line


# -- the supervisor's screen for logs ----------------------------------------------------------


def progress(env_steps: int, seq: int) -> Progress:
    return Progress(
        run_id="a",
        sender="learner",
        seq=seq,
        policy_version=2,
        env_steps=env_steps,
        updates=9,
        replay_size=env_steps,
        replay_bytes=0,
        utd=1.0,
        policy_lag_min=0,
        policy_lag_avg=0.0,
        policy_lag_max=0,
        ingest_steps_per_s=0.0,
        updates_per_s=0.0,
        learner_waiting=False,
        learner_wait_s=0.0,
        actors_should_pause=False,
        allowed_env_steps=1000,
        init_steps_done=True,
        drops={},
    )


def result(success: float, step: int, fail: str = "") -> EvalResult:
    return EvalResult(
        run_id="a",
        sender="eval-all",
        seq=step,
        policy_version=2,
        env_step=step,
        camera_set="all",
        cameras=("cam_a", "cam_b"),
        episodes=2,
        mean_return=1.0,
        std_return=0.0,
        success_rate=success,
        any_success_rate=success,
        fail_schedule=fail,
    )


def test_evaluator_rows_are_keyed_by_camera_set_and_failures(tmp_path: Path) -> None:
    cfg = preset("smoke", run_id="a", runs_dir=str(tmp_path), total_steps=300)
    console = Console(width=200, file=open(tmp_path / "screen.txt", "w"))  # noqa: SIM115
    sup = Supervisor(cfg, console=console)
    assert (tmp_path / "a" / r.ENDPOINTS).is_file()
    sup.record(progress(150, 1))
    sup.record(result(0.5, 100))
    sup.record(result(0.25, 150))
    sup.record(result(0.0, 150, fail="cam_a@5"))  # a joined `evaluate --fail`: its own row
    text = sup.summary()
    assert "all: best success 0.50 at 100 steps, last 0.25 at 150" in text
    assert "all (failing cam_a@5): best success 0.00 at 150 steps" in text
    assert f"resume: mvd-cluster up --run a --runs-dir {tmp_path}" in text
    line = sup.progress_line()
    assert line.startswith("run a: env steps 150/300 (50 %)") and "all 0.25" in line
    console.print(sup.table())
    console.file.close()
    screen = (tmp_path / "screen.txt").read_text()
    assert "cam_a@5" in screen and screen.count("│ all ") == 2


def test_env_steps_per_s_is_a_windowed_average_never_a_spurious_zero() -> None:
    rate = WindowRate(window_s=30)
    assert rate.per_s() is None
    for t, steps in [(0, 0), (1, 100), (2, 100), (3, 100), (4, 400)]:  # chunks arrive in bursts
        rate.add(float(t), steps)
        if t >= 1:
            assert rate.per_s() == pytest.approx(steps / t)
    w = WindowRate(window_s=2)
    for t, steps in [(0, 0), (1, 10), (2, 10), (3, 40), (4, 40)]:
        got = w.add(float(t), steps)
    assert got == pytest.approx((40 - 10) / (4 - 2))
    w.add(5.0, 5)  # the count went back: a learner resumed from an older checkpoint
    assert w.per_s() is None and w.add(6.0, 25) == pytest.approx(20.0)


def test_a_slow_run_reads_a_steady_rate_over_its_last_min_count_steps() -> None:
    # an MVD run at ~0.33 env steps/s: a 10-step chunk 15 or 45 s after the one before (updates
    # of uneven length), progress every second
    chunk_at = [0]
    while chunk_at[-1] < 1200:
        chunk_at.append(chunk_at[-1] + (15 if len(chunk_at) % 2 else 45))
    plain, steady = WindowRate(window_s=30), WindowRate(window_s=30, min_count=100)
    seen_plain, seen_steady = [], []
    for t in range(1200):
        steps = 10 * sum(1 for c in chunk_at if c <= t)
        a, b = plain.add(float(t), steps), steady.add(float(t), steps)
        if t >= 600:
            seen_plain.append(a or 0.0)
            seen_steady.append(b or 0.0)
    assert min(seen_plain) == 0.0 and max(seen_plain) > 0.6  # 0.0, 0.3 and 0.6 in turn
    assert min(seen_steady) > 0.28 and max(seen_steady) < 0.40  # 100-110 steps over ~300 s
    # a run that stopped: the rate falls to 0 once the last steps are max_window_s old
    w = WindowRate(window_s=30, min_count=100, max_window_s=600)
    for t in range(300):
        w.add(float(t), 10 * (t // 30))
    assert (w.per_s() or 0.0) > 0.3
    for t in range(300, 1000):
        w.add(float(t), 90)
    assert w.per_s() == 0.0


# -- training episodes, per actor --------------------------------------------------------------


def chunk(
    sender: str, seq: int, first: int, rewards: list[float], end: bool, success: bool
) -> TransitionChunk:
    n = len(rewards)
    k = n + 1 if first == 0 else n
    return TransitionChunk(
        run_id="a",
        sender=sender,
        seq=seq,
        policy_version=1,
        episode_id=7,
        first_step=first,
        frames={"cam_a": np.zeros((k, 3, 4, 4), np.uint8)},
        actions=np.zeros((n, 2), np.float32),
        rewards=np.array(rewards, np.float32),
        terminated=np.zeros(n, bool),
        truncated=np.array([False] * (n - 1) + [end]),
        success=np.array([False] * (n - 1) + [success]),
    )


def test_training_episode_return_and_success_per_actor() -> None:
    eps = TrainingEpisodes()
    assert math.isnan(eps.columns()["episode_return"])
    assert eps.add(chunk("actor0", 1, 0, [1.0, 2.0], False, False), 2) is None
    assert eps.add(chunk("actor1", 1, 0, [5.0], False, False), 3) is None
    row = eps.add(chunk("actor0", 2, 2, [3.0], True, True), 4)
    assert row is not None and (row["actor"], row["return"], row["steps"], row["success"]) == (
        "actor0",
        6.0,
        3,
        1,
    )
    # a lost chunk of actor1 (first_step 3, not 1): its episode's return is unknown, not counted
    assert eps.add(chunk("actor1", 3, 3, [1.0], True, False), 5) is None
    assert eps.columns() == {"episodes": 1, "episode_return": 6.0, "episode_success": 1.0}


def test_a_csv_begun_by_older_code_keeps_its_header(tmp_path: Path) -> None:
    path = tmp_path / "progress.csv"
    path.write_text("time,env_steps\n1,10\n")
    CsvLog(path, PROGRESS_COLUMNS).append({"time": 2, "env_steps": 20, "episodes": 3})
    assert path.read_text() == "time,env_steps\n1,10\n2,20\n"


def test_a_serial_run_has_no_nan_columns_and_its_name_is_not_reused(tmp_path: Path) -> None:
    from deploy.serial import run_serial

    cfg = preset("smoke", run_id="s1", runs_dir=str(tmp_path), total_steps=200)
    run_serial(cfg, show_progress=False)
    table = CsvLog(tmp_path / "s1" / "progress.csv", PROGRESS_COLUMNS).read()

    def number(v: str) -> bool:
        try:
            return not math.isnan(float(v))
        except ValueError:
            return False

    # every column holds numbers but the one of another method (a VIB run's KL term)
    assert [k for k in PROGRESS_COLUMNS if not any(number(row[k]) for row in table)] == ["vib_kl"]
    assert CsvLog(tmp_path / "s1" / "episodes.csv", ()).read()
    n = len(table)
    line = one_line_exit_2(cli_here("serial", "--run", "s1", "--runs-dir", str(tmp_path)))
    assert "serial runs do not resume" in line  # issue 16: it appended a second experiment
    assert len(CsvLog(tmp_path / "s1" / "progress.csv", PROGRESS_COLUMNS).read()) == n


def test_a_learner_started_alone_makes_its_run_live(tmp_path: Path) -> None:
    from mvd.runlog import LEARNER_LOCK
    from runtime.locks import try_lock

    folder = smoke_run(tmp_path)
    lock = try_lock(folder / LEARNER_LOCK)  # as learner/worker.py holds it
    assert lock is not None
    try:
        assert r.is_live(folder) and r.holder(folder) is None
        with pytest.raises(r.RunBusyError, match="run a is live"):
            r.check_not_live(folder, "a")
    finally:
        lock.close()
    assert not r.is_live(folder)
