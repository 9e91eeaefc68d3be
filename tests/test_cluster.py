"""End to end: `mvd-cluster up` with real processes over Zenoh on loopback, a standalone
evaluator joining it, and the serial mode's determinism."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from cluster_helpers import EXE, free_port, pids, rows

from deploy.serial import run_serial
from mvd.config import preset


def leftover_processes(marker: str) -> list[int]:
    return pids(marker)


STEPS = 1000  # outlasts the joining evaluator; up to 6 evaluations, every other one filmed


@pytest.mark.timeout(400)
def test_up_smoke_cluster_with_a_standalone_evaluator(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    runs = tmp_path / "runs"
    common = ["--preset", "smoke", "--run", "e2e", "--runs-dir", str(runs)]
    up = subprocess.Popen(
        [
            str(EXE),
            "up",
            "--actors",
            "2",
            "--steps",
            str(STEPS),
            "--listen",
            endpoint,
            "--no-live",
            "--set",
            "evaluator.video_every=2",
            *common,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        progress = runs / "e2e" / "progress.csv"
        deadline = time.monotonic() + 120
        while not (progress.exists() and len(rows(progress)) >= 2):
            assert up.poll() is None, up.stdout.read() if up.stdout else ""
            assert time.monotonic() < deadline, "the learner never reported progress"
            time.sleep(0.2)
        # a second shell joins the running cluster and evaluates one camera
        ev = subprocess.run(
            [
                str(EXE),
                "evaluate",
                "--cameras",
                "cam_b",
                "--connect",
                endpoint,
                "--eval-episodes",
                "2",
                *common,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert ev.returncode == 0, ev.stdout + ev.stderr
        assert "cam_b: env step" in ev.stdout
        out, _ = up.communicate(timeout=300)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
    assert up.returncode == 0, out
    run = runs / "e2e"
    prog = rows(run / "progress.csv")
    last = prog[-1]
    assert int(last["env_steps"]) >= STEPS
    init = preset("smoke").learner.init_steps
    assert int(last["updates"]) == pytest.approx(int(last["env_steps"]) - init, rel=0.1)
    assert float(last["utd"]) == pytest.approx(1.0, rel=0.1)
    assert int(last["acting_policy_version"]) > 1, "actors never acted with newer weights"
    evals = rows(run / "eval.csv")
    assert {r["camera_set"] for r in evals} == {"all", "cam_a", "cam_b"}
    assert max(int(r["env_step"]) for r in evals) >= STEPS
    assert (run / "config.json").exists() and list((run / "checkpoints").glob("*.pt"))
    # each evaluator process films its 1st, 3rd, 5th... evaluation and the final one (its first
    # is at step 0 only if it started before the learner's first update: not on a busy machine;
    # a busy evaluator skips the steps it could not evaluate in time, so at least 4 of 6)
    for ev_name in ("eval-all", "eval-cam_a", "eval-cam_b"):
        filmed = sorted(
            int(p.stem.rsplit("-step", 1)[1]) for p in (run / "videos").glob(f"{ev_name}-step*.mp4")
        )
        steps = [int(r["env_step"]) for r in evals if r["evaluator"].split("@")[0] == ev_name]
        due = [s for i, s in enumerate(steps) if i % 2 == 0 or s >= STEPS]
        assert len(steps) >= 4 and filmed == due and filmed[-1] >= STEPS, (ev_name, steps, filmed)
    # a run without faults: no actor ever found the learner unreachable (at start its progress
    # can come before its transitions subscription is matched: the first chunk waits for it)
    for log_file in (run / "logs").glob("actor*.log"):
        assert "learner unreachable" not in log_file.read_text(), log_file.read_text()[-2000:]
    # each evaluator's lines carry its camera set's name, as its log file and eval.csv do
    said = (run / "logs" / "eval-all.log").read_text().splitlines()
    assert said and all(ln.split()[1] == "eval-all" for ln in said if ln[:2].isdigit()), said[:3]
    assert not leftover_processes(str(run / "config.json"))


def test_serial_mode_is_deterministic(tmp_path: Path) -> None:
    def once(name: str) -> list[tuple[str, int, float, float]]:
        cfg = preset(
            "smoke",
            runs_dir=str(tmp_path),
            run_id=name,
            total_steps=250,
            learner={"init_steps": 100},
            evaluator={"eval_every": 100, "eval_episodes": 2},
        )
        return [
            (r.camera_set, r.env_step, r.mean_return, r.success_rate)
            for r in run_serial(cfg, show_progress=False)
        ]

    a, b = once("a"), once("b")
    assert a == b and len(a) >= 6
