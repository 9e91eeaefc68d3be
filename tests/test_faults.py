"""Faults a running cluster must survive (issue 8): killed actors and learners, garbage on the
wire, Ctrl-C, corrupt checkpoints (a finished run resumed: tests/test_runs_cluster.py). Real
processes over Zenoh on loopback."""

from __future__ import annotations

import multiprocessing as mp
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from cluster_helpers import finish, pids, rows, start_up, wait_for

from mvd.checkpoint import list_checkpoints, load_latest, save_checkpoint

FAST_CKPT = ["--set", "learner.checkpoint_every_s=2"]


def updates(run: Path) -> int:
    r = rows(run / "progress.csv")
    return int(r[-1]["updates"]) if r else 0


@pytest.mark.timeout(300)
def test_a_sigkilled_actor_is_restarted_a_sigkilled_learner_resumes_and_the_run_finishes(
    tmp_path: Path,
) -> None:
    runs = tmp_path / "runs"
    # A budget far past the two kills (they come within ~200 updates, ~800 env steps at QUICK's
    # pace): the learner must still be running when it is killed, on an idle machine too.
    steps = 3000
    up, _ = start_up(
        runs, "kill", "--actors", "2", "--steps", str(steps), "--evaluators", "none", *FAST_CKPT
    )
    run = runs / "kill"
    actor0 = f"roles actor --config {run}/config.json --index 0"
    learner = f"roles learner --config {run}/config.json"
    try:
        # an actor killed: the supervisor starts a new one at once and training goes on
        wait_for(lambda: updates(run) > 20, 120, "the learner to update")
        (victim,) = pids(actor0)
        before = updates(run)
        t0 = time.monotonic()
        subprocess.run(["kill", "-KILL", str(victim)], check=True)
        new = wait_for(lambda: [p for p in pids(actor0) if p != victim], 10, "a new actor0")
        back_s = time.monotonic() - t0
        assert new and back_s < 10
        wait_for(lambda: updates(run) > before + 20, 60, "updates to keep rising")
        # the learner killed: a new one resumes from the newest checkpoint
        wait_for(
            lambda: len(list_checkpoints(run / "checkpoints")) >= 1 and updates(run) > 50,
            120,
            "a checkpoint",
        )
        alive = pids(learner)
        assert len(alive) == 1, f"learner processes {alive}: finished before the kill?"
        (victim,) = alive
        subprocess.run(["kill", "-KILL", str(victim)], check=True)
        ckpt_path, ckpt = load_latest(run / "checkpoints")  # type: ignore[misc]
        wait_for(lambda: [p for p in pids(learner) if p != victim], 20, "a new learner")
        out = finish(up, 240)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, out
    assert "actor0 exited with status -9" in out and "learner exited with status -9" in out
    log = (run / "logs" / "learner.log").read_text()
    resumed = int(ckpt["counters"]["updates"])
    assert f"at {resumed} updates" in log or "resumed from" in log
    final_path, final = load_latest(run / "checkpoints")  # type: ignore[misc]
    assert final_path != ckpt_path
    # counters and optimiser state carried on: the agent's own step count and Adam's step
    # count equal the learner's total updates (they would restart from 0 otherwise)
    c = final["counters"]
    assert c["updates"] > resumed and c["env_steps"] >= steps
    # nothing the killed learner had ingested since its checkpoint is missing: the actors
    # resent it to the new one (their chunks are kept until a checkpoint holds them)
    assert c["seq_gaps"] == 0, c
    assert int(rows(run / "progress.csv")[-1]["env_steps"]) >= steps
    assert c["policy_version"] >= int(ckpt["counters"]["policy_version"])
    assert int(final["agent"]["step"]) == c["updates"]
    critic_opt = final["agent"]["optimizers"]["critic"]["state"]
    adam_steps = {int(torch.as_tensor(s["step"]).item()) for s in critic_opt.values()}
    assert adam_steps == {c["updates"]}


def _rogue(endpoint: str, run: str, n: int) -> None:
    """Publish `n` bad messages on the transitions and weights keys of `run`."""
    from protocol import encode, keys
    from protocol.messages import Weights
    from protocol.zenoh_transport import ZenohSettings, ZenohTransport

    t = ZenohTransport(ZenohSettings(mode="client", connect=(endpoint,)))
    rng = np.random.default_rng(0)
    good = encode(
        Weights(
            run_id=run,
            sender="rogue",
            seq=0,
            policy_version=999,
            tensors={"w": np.zeros(4, np.float32)},
        )
    )
    foreign = encode(
        Weights(
            run_id="other",
            sender="rogue",
            seq=0,
            policy_version=1,
            tensors={"w": np.zeros(4, np.float32)},
        )
    )
    variants = [
        lambda: rng.bytes(int(rng.integers(1, 300))),  # malformed
        lambda: good[: len(good) // 2],  # truncated
        lambda: foreign,  # foreign run
        lambda: good.replace(b"schema_version", b"schema_versioX"),  # missing/extra field
    ]
    for i in range(n):
        if i % 100 == 0:  # now and then a big one (oversized for nothing, undecodable)
            payload = bytes(rng.integers(0, 256, 1_000_000, dtype=np.uint8))
        else:
            payload = variants[i % len(variants)]()
        key = keys.transitions_key(run, "x") if i % 2 else keys.weights_key(run)
        t.publish(key, payload)
    t.close()


@pytest.mark.timeout(300)
def test_garbage_on_the_wire_is_counted_and_dropped_and_ctrl_c_stops_every_process(
    tmp_path: Path,
) -> None:
    runs = tmp_path / "runs"
    # access control off: the garbage must reach the processes (with it on, Zenoh refuses the
    # rogue session before anything is decoded; tests/test_runs_access.py)
    # A budget no test reaches: the run trains through the garbage and on, then Ctrl-C.
    up, endpoint = start_up(
        runs,
        "rogue",
        "--actors",
        "2",
        "--steps",
        "100000",
        "--evaluators",
        "all",
        "--set",
        "network.access_control=false",
    )
    run = runs / "rogue"
    marker = f"--config {run}/config.json"

    def dropped() -> int:
        r = rows(run / "progress.csv")
        return int(r[-1]["dropped"]) if r else 0

    try:
        wait_for(lambda: updates(run) > 10, 120, "training to start")
        p = mp.get_context("spawn").Process(target=_rogue, args=(endpoint, "rogue", 10_000))
        p.start()
        p.join(120)
        assert p.exitcode == 0
        after = updates(run)
        wait_for(lambda: dropped() >= 1000, 60, "the learner to count the garbage")
        wait_for(lambda: updates(run) > after + 50, 60, "training to go on after the garbage")
        wait_for(lambda: rows(run / "eval.csv"), 60, "an evaluation")
        # Ctrl-C: every child (learner, two actors, the evaluator) gone within 15 s
        assert len(pids(marker)) >= 4
        up.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        wait_for(lambda: not pids(marker), 15, "every child to exit")
        assert time.monotonic() - t0 < 15
        out = finish(up, 60)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 130, out  # stopped by the Ctrl-C, not by the garbage
    assert "exited with status" not in out  # no process crashed on the way
    assert {r["camera_set"] for r in rows(run / "eval.csv")} == {"all"}
    assert list_checkpoints(run / "checkpoints")  # the learner's last, written on the way out


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_one(tmp_path: Path) -> None:
    state = {"counters": {"updates": 1}, "agent": {"w": torch.ones(3)}}
    save_checkpoint(tmp_path, 1, state, keep=3)
    newest = save_checkpoint(tmp_path, 2, {**state, "counters": {"updates": 2}}, keep=3)
    newest.write_bytes(newest.read_bytes()[:100])  # truncated
    said: list[str] = []
    found = load_latest(tmp_path, log=said.append)
    assert found is not None
    path, loaded = found
    assert loaded["counters"]["updates"] == 1 and path != newest
    assert str(newest) in said[0] and "falling back" in said[0]
