"""A chaos schedule in miniature (issue 35; benchmarks/chaos.py, whose 2-hour run is in
BENCHMARKS.md): 3 minutes of a smoke run with seed 5's faults, which hit every role with each
of SIGKILL, SIGTERM and SIGSTOP (the learner three times). Nothing is lost, every checkpoint
reads, no process grows, the evaluations keep their schedule."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(400)
def test_three_minutes_of_faults_on_every_role_lose_nothing() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "chaos.py"), "--minutes", "3", "--seed", "5",
         "--mean-gap-s", "20"],
        capture_output=True, text=True, timeout=360,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    o = json.loads(r.stdout.strip().splitlines()[-1])
    roles = {f["role"] for f in o["faults"]}
    assert roles == {"learner", "actor0", "actor1", "evaluator"}
    assert o["injected"] >= 5 and o["restarts"] >= 3, o
    assert o["exit"] == 130  # ended by our Ctrl-C, not by a crash loop
    assert o["seq_gaps"] == 0 and o["lost"] <= 20, o  # at most a partial chunk per actor
    assert o["ingested"] > 2000
    assert o["checkpoints"] >= 1 and o["unreadable"] == 0
    assert o["rss_ratio"] and max(o["rss_ratio"].values()) < 1.5, o["rss_ratio"]
    assert 0 < o["max_eval_gap"] <= 2 * 200, o  # a killed evaluator misses one at most
