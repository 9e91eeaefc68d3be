"""Faults between hosts (issue 35): the link between two hosts (network namespaces, a veth
pair) goes down for 30 s (and, marked slow, 3 min) in the middle of a run. The learner is on
host A, an actor and an evaluator on host B. The actor steps on within its bounds while cut off
and says so; when the link is back every chunk it produced reaches the learner (no sequence
gap, nothing dropped), the evaluator goes on and the run finishes."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from cluster_helpers import EXE, QUICK, rows, wait_for
from netns_helpers import A_IP, Hosts, Procs

from mvd.checkpoint import load_latest

RUN = "part"


def env_steps(run: Path) -> int:
    progress = rows(run / "progress.csv")
    return int(progress[-1]["env_steps"]) if progress else 0


@pytest.mark.timeout(600)
@pytest.mark.parametrize(
    "cut_s", [30.0, pytest.param(180.0, marks=pytest.mark.slow, id="3min")], ids=str
)
def test_a_partition_loses_nothing_and_the_run_finishes(
    hosts: Hosts, procs: Procs, tmp_path: Path, cut_s: float
) -> None:
    runs = tmp_path / "runs"
    run = runs / RUN
    common = ("--preset", "smoke", "--run", RUN, "--runs-dir", str(runs))
    endpoint = f"tcp/{A_IP}:7447"
    learner = procs.start(
        "learner",
        [
            *hosts.on(hosts.a),
            str(EXE),
            "learner",
            *common,
            *QUICK,
            "--set",
            "total_steps=3000",
            "--listen",
            endpoint,
        ],
        cwd=tmp_path,
    )
    actor = procs.start(
        "actor",
        [*hosts.on(hosts.b), str(EXE), "actor", *common, "--connect", endpoint],
        cwd=tmp_path,
    )
    wait_for(lambda: env_steps(run) >= 600, 120, "the learner's progress past 600 steps")
    evaluate = [str(EXE), "evaluate", "--follow", *common, "--connect", endpoint]
    evaluator = procs.start("evaluator", [*hosts.on(hosts.b), *evaluate], cwd=tmp_path)
    wait_for(
        lambda: [r for r in rows(run / "eval.csv") if int(r["env_step"]) >= 600],
        60,
        "an evaluation from host B",
    )
    before = env_steps(run)
    hosts.link(up=False)
    cut_at = time.monotonic()
    time.sleep(cut_s)
    during = env_steps(run)
    hosts.link(up=True)
    assert during - before <= 60, (before, during)  # nothing came through the cut link
    wait_for(lambda: env_steps(run) > during + 200, 90, "env steps to flow again")
    back_s = time.monotonic() - cut_at - cut_s

    assert learner.wait(180) == 0, procs.output(learner)[-3000:]
    assert actor.wait(60) == 0, procs.output(actor)[-3000:]
    assert evaluator.wait(60) == 0, procs.output(evaluator)[-3000:]
    said = procs.output(actor)
    assert "partitioned: the learner is unreachable" in said, said[-3000:]
    # it knew within Zenoh's lease (10 s) and said when it was back: the chunks it stepped
    # in the rate limiter's allowance meanwhile (published into the cut link before it knew, or
    # held after) are in the learner's counters below
    spell = [int(m) for m in re.findall(r"back after (\d+) s partitioned", said)]
    assert spell and cut_s - 15 <= spell[0] <= cut_s + 15, said[-3000:]
    _, final = load_latest(run / "checkpoints")  # type: ignore[misc]
    c = final["counters"]
    assert c["env_steps"] >= 3000 and c["seq_gaps"] == 0, c  # every chunk, in order, once
    last = rows(run / "progress.csv")[-1]
    assert int(last["dropped"] or 0) == 0 and int(last["seq_gaps"] or 0) == 0, last
    evals = rows(run / "eval.csv")
    assert max(int(r["env_step"]) for r in evals) >= 3000  # the evaluator came back: final eval
    assert back_s < 60, back_s
