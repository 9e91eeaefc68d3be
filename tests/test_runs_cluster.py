"""Issue 16 end to end: two `up` smoke runs at once on one machine without --listen, joined by
name with no preset (and as from another host: --connect only), a live name refused, a
finished run refused without a larger budget, then resumed with one (its CSVs appended, its
counters going on), then started over with --new (four real `up` runs, ~1 min on 2 cores)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from pathlib import Path

import pytest
from cluster_helpers import EXE, QUICK, cli_here, pids, rows, wait_for


def up(runs: Path, run: str, *extra: str) -> subprocess.Popen[str]:
    """`up` with no --listen and piped output (no terminal: progress lines)."""
    return subprocess.Popen(
        [
            str(EXE),
            "up",
            "--run",
            run,
            "--runs-dir",
            str(runs),
            "--actors",
            "1",
            "--log-every",
            "2",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def cli(
    *args: str, timeout: float = 120, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(EXE), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def stop(proc: subprocess.Popen[str]) -> None:
    """Ctrl-C (the supervisor stops its children), then kill if it overruns."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def output(proc: subprocess.Popen[str], timeout: float) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        stop(proc)
        raise AssertionError("the run did not finish in time") from None
    return out


def no_nan_columns(path: Path) -> list[str]:
    """Columns of a CSV that never hold a number."""
    table = rows(path)
    assert table, path

    def number(v: str) -> bool:
        try:
            return not math.isnan(float(v))
        except ValueError:
            return False

    return [k for k in table[0] if not any(number(row[k]) for row in table)]


@pytest.mark.timeout(420)
def test_two_runs_at_once_without_listen_then_refusals_and_a_resume(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    # a: a budget no join reaches (no evaluators of its own: the joined ones are its
    # evaluations), stopped with Ctrl-C after the three joins. b: QUICK, to its budget
    a = up(runs, "a", "--preset", "smoke", "--steps", "100000", "--evaluators", "none", *QUICK)
    b = up(runs, "b", "--preset", "smoke", "--steps", "300", "--evaluators", "all", *QUICK)
    try:
        wait_for(lambda: len(rows(runs / "a" / "progress.csv")) >= 2, 150, "run a's progress")
        eps = {n: json.loads((runs / n / "endpoints.json").read_text())["connect"] for n in "ab"}
        assert eps["a"] != eps["b"], eps  # each took a free port of its own
        # the same name while it is live: one line, exit 2
        again = cli_here("up", "--run", "a", "--runs-dir", str(runs), "--preset", "smoke")
        assert again.returncode == 2 and "run a is live" in again.stderr, again.stderr
        # joined by name: the run's config and endpoints, no --preset, no --connect
        ev = cli(
            "evaluate",
            "--run",
            "a",
            "--runs-dir",
            str(runs),
            "--cameras",
            "cam_b",
            "--eval-episodes",
            "1",
        )
        assert ev.returncode == 0, ev.stdout + ev.stderr
        assert "cam_b: env step" in ev.stdout
        # what it will do, before it joins
        assert "as eval-cam_b-joined" in ev.stderr and "1 episodes of up to 20 env steps on 1 " in (
            ev.stderr
        )
        assert "camera(s) once" in ev.stderr
        joined = [
            r["evaluator"] for r in rows(runs / "a" / "eval.csv") if "joined" in r["evaluator"]
        ]
        assert joined and joined[0].startswith("eval-cam_b-joined"), joined  # an id of its own
        # from "another host": no run folder, only --connect and the run's credentials (a
        # copy of runs/a/access); the learner serves the config
        far, creds = tmp_path / "other-host", {"MVD_ACCESS_DIR": str(runs / "a" / "access")}
        st = cli(
            "status", "--run", "a", "--runs-dir", str(far), "--connect", eps["a"][0], env=creds
        )
        assert st.returncode == 0 and "smoke" in st.stdout, st.stdout + st.stderr
        ev = cli(
            "evaluate",
            "--run",
            "a",
            "--runs-dir",
            str(far),
            "--connect",
            eps["a"][0],
            "--cameras",
            "cam_a",
            "--eval-episodes",
            "1",
            env=creds,
        )
        assert ev.returncode == 0 and "cam_a: env step" in ev.stdout, ev.stdout + ev.stderr
        assert "warning" not in ev.stderr, ev.stderr  # same install: same code version
        out_b = output(b, 240)
        a.send_signal(signal.SIGINT)
        out_a = output(a, 60)
    finally:
        stop(a)
        stop(b)
    assert a.returncode == 130, out_a  # stopped by the Ctrl-C, cleanly
    assert "exited with status" not in out_a
    assert b.returncode == 0, out_b
    assert "run b: env steps" in out_b  # progress lines with no terminal
    assert f"run folder: {runs / 'b'}" in out_b and "all: best success" in out_b
    assert f"train on: mvd-cluster up --run b --runs-dir {runs} --steps 600" in out_b
    for n in "ab":
        # every column holds numbers but the one of another method (a VIB run's KL term)
        assert no_nan_columns(runs / n / "progress.csv") == ["vib_kl"]
        assert {r["actor"] for r in rows(runs / n / "episodes.csv")} == {"actor0"}
    assert not pids(str(runs / "a" / "config.json")) and not pids(str(runs / "b" / "config.json"))

    # finished without a larger budget: says so, exit 2, nothing starts
    done = cli_here("up", "--run", "b", "--runs-dir", str(runs))
    assert done.returncode == 2 and "run b is finished" in done.stderr, done.stderr
    # a larger budget resumes it (its saved config, no --preset) and says from where
    first_progress, first_eval = rows(runs / "b" / "progress.csv"), rows(runs / "b" / "eval.csv")
    assert int(first_progress[-1]["env_steps"]) == 300
    c = up(runs, "b", "--steps", "500")
    try:
        out_c = output(c, 240)
    finally:
        stop(c)
    assert c.returncode == 0, out_c
    assert "resuming run b from checkpoint" in out_c and "replay" in out_c
    # the CSVs appended, not rewritten; counters go on from where they were
    progress, evals = rows(runs / "b" / "progress.csv"), rows(runs / "b" / "eval.csv")
    assert progress[: len(first_progress)] == first_progress
    assert evals[: len(first_eval)] == first_eval and len(evals) > len(first_eval)
    # the resumed evaluators go on with the schedule (every 200): the first run's final
    # evaluation at 300 holds the slot 200-399, so the resume step is not evaluated again
    assert max(int(r["env_step"]) for r in first_eval) == 300, first_eval
    assert min(int(r["env_step"]) for r in evals[len(first_eval) :]) >= 400, evals
    steps = [int(r["env_steps"]) for r in progress[len(first_progress) :]]
    assert min(steps) >= 300 and max(steps) >= 500
    updates_after = [int(r["updates"]) for r in progress[len(first_progress) :]]
    assert min(updates_after) >= int(first_progress[-1]["updates"])
    # the resumed run's actor0 (incarnation 0 in its `up`) took the next incarnation: its
    # episodes are new ones, not a replay of the first `up`'s (episode id = incarnation << 32 | k)
    incarnations = [int(r["episode_id"]) >> 32 for r in rows(runs / "b" / "episodes.csv")]
    assert set(incarnations) == {0, 1} and incarnations == sorted(incarnations), incarnations
    assert not pids(str(runs / "b" / "config.json"))

    # --new: the old folder aside, the same experiment (its saved config) from step 0
    d = up(runs, "b", "--new", "--steps", "200")
    try:
        out_d = output(d, 240)
    finally:
        stop(d)
    assert d.returncode == 0, out_d
    assert "--new: moved the old run b to" in out_d and "from its saved config" in out_d
    (aside,) = (runs / "replaced").iterdir()
    assert int(rows(aside / "progress.csv")[-1]["env_steps"]) >= 500
    assert int(rows(runs / "b" / "progress.csv")[0]["env_steps"]) < 200  # started over
