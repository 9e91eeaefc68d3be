"""A chaos schedule in miniature (issue 35; benchmarks/chaos.py, whose 2-hour run is in
BENCHMARKS.md): 2.5 minutes of a smoke run deployed over two hosts (network namespaces) with
seed 605's faults (mean gap 5 s): every role signalled (SIGKILL, SIGTERM, SIGSTOP; the learner
killed twice), a 35 s partition, a restart of the actors' host, a full disk for 18 s, then a
burst of kills. Nothing is lost but the unfinished chunks of the actor processes that ended,
every checkpoint reads, no process grows, the evaluations keep their schedule (but for those
due while the evaluator's host was down), and the processes said what happened."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"SIGKILL", "SIGTERM", "SIGSTOP", "partition", "disk-full", "host-restart"}


@pytest.mark.timeout(360)
@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None,
    reason="two hosts need network namespaces (root, iproute2)",
)
def test_minutes_of_every_fault_over_two_hosts_lose_nothing() -> None:
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "chaos.py"),
            "--minutes",
            "2.5",
            "--seed",
            "605",
            "--mean-gap-s",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=330,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    o = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(o["kinds"]) == KINDS, o["kinds"]
    signalled = {f["target"] for f in o["faults"] if f["fault"].startswith("SIG")}
    assert signalled == {"learner", "actor0", "actor1", "evaluator"}
    assert o["exit"] == 0, o  # the learner stopped cleanly at the end, not by a crash loop
    assert o["restarts"] >= 6, o
    assert o["seq_gaps"] == 0 and not o["drops"], o
    assert o["lost"] <= o["lost_bound"], o  # the actors' unfinished chunks at most
    assert o["ingested"] > 600, o  # the run went on (1,560 env steps when run alone)
    assert o["checkpoints"] >= 1 and o["unreadable"] == 0, o
    assert o["rss_ratio"] and max(o["rss_ratio"].values()) < 1.5, o["rss_ratio"]
    # a restarted evaluator evaluates the newest weights: what fell due while it was away (a
    # host restart: 30 s and its start) is skipped, not queued
    assert 0 < o["max_eval_gap"] <= 3 * 200, o
    said = o["said"]
    # "back" comes from an actor that outlives the learner's absence (a cut link or a killed
    # learner: its liveliness token goes). How many do depends on how fast the learner starts
    # again: the one killed at 77.6 s is back before actor1's kill at 82.8 s on an idle
    # machine, not always on a loaded one (a clean clone beside the study once had 1).
    # tests/test_partition.py checks the messages and the spell exactly.
    assert said["partitioned"] >= 2 and said["back"] >= 1 and said["disk full"] >= 1, said
