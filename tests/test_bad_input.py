"""Input that does not fit the run is counted and dropped, never fatal (issue 17): chunks the
learner cannot store, weights that do not fit the policy, config files that do not parse."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from actors.actor import Actor
from actors.evaluator import Evaluator
from deploy.cli import app
from learner.core import MAX_SEQ_JUMP, Learner
from mvd.config import ConfigError, RunConfig, load_config_file, preset
from protocol.messages import TransitionChunk, Weights


def smoke(tmp_path: Path, **over: object) -> RunConfig:
    return preset("smoke", runs_dir=str(tmp_path), **over)


def chunks(actor: Actor, n: int) -> list[TransitionChunk]:
    out: list[TransitionChunk] = []
    while len(out) < n:
        c = actor.step()
        if c is not None:
            out.append(c)
    return out


def _frames(c: TransitionChunk, f: Callable[[np.ndarray], np.ndarray]) -> dict[str, np.ndarray]:
    return {cam: f(x) for cam, x in c.frames.items()}


BAD_CHUNKS = {  # case: (counter, change)
    "image_size": (
        "bad_chunk_frames",
        lambda c: dataclasses.replace(
            c, frames=_frames(c, lambda x: np.zeros((*x.shape[:2], 8, 8), np.uint8))
        ),
    ),
    "unknown_camera": (
        "bad_chunk_cameras",
        lambda c: dataclasses.replace(c, frames={**c.frames, "cam_z": c.frames["cam_a"]}),
    ),
    "missing_camera": (
        "bad_chunk_cameras",
        lambda c: dataclasses.replace(c, frames={"cam_a": c.frames["cam_a"]}),
    ),
    "action_size": (
        "bad_chunk_actions",
        lambda c: dataclasses.replace(c, actions=np.zeros((c.steps, 5), np.float32)),
    ),
}


def test_learner_counts_other_chunks_its_replay_refuses(tmp_path) -> None:
    cfg = smoke(tmp_path, learner={"replay_capacity": 4})
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    c = chunks(actor, 1)[0]
    assert c.steps > 4
    assert not learner.ingest(c)  # longer than the replay holds
    assert learner.progress_message({}).drops["bad_chunk"] == 1
    actor.close()


@pytest.mark.parametrize("case", list(BAD_CHUNKS))
def test_learner_counts_and_drops_a_chunk_that_does_not_fit_the_run(tmp_path, case) -> None:
    reason, change = BAD_CHUNKS[case]
    cfg = smoke(tmp_path)
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    good = chunks(actor, 3)
    assert learner.ingest(good[0])
    size, steps = len(learner.replay), learner.counters.env_steps
    assert not learner.ingest(change(good[1]))  # no exception
    assert (len(learner.replay), learner.counters.env_steps) == (size, steps)
    drops = learner.progress_message({}).drops
    assert drops[reason] == 1 and drops["seq_gaps"] == 0
    # the learner goes on: the next good chunk is stored, no gap counted for the bad one
    assert learner.ingest(good[2])
    assert learner.counters.env_steps == steps + good[2].steps
    assert learner.progress_message({}).drops["seq_gaps"] == 0
    actor.close()


def test_learner_counts_a_proprio_mismatch(tmp_path) -> None:
    cfg = smoke(tmp_path, env={"proprio": True})
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    c = chunks(actor, 1)[0]
    assert c.proprio is not None
    bad = dataclasses.replace(c, proprio=np.zeros((len(c.proprio), 7), np.float32))
    assert not learner.ingest(bad)
    assert not learner.ingest(dataclasses.replace(c, proprio=None, seq=c.seq + 1))
    assert learner.progress_message({}).drops["bad_chunk_proprio"] == 2
    assert learner.ingest(dataclasses.replace(c, seq=c.seq + 2))
    actor.close()


def test_an_implausible_sequence_jump_is_dropped_not_counted_as_gaps(tmp_path) -> None:
    cfg = smoke(tmp_path)
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    c1, c2, c3 = chunks(actor, 3)
    learner.ingest(c1)
    size = len(learner.replay)
    assert not learner.ingest(dataclasses.replace(c2, seq=c1.seq + MAX_SEQ_JUMP + 1))
    assert len(learner.replay) == size
    drops = learner.progress_message({}).drops
    assert drops["implausible_seq"] == 1 and drops["seq_gaps"] == 0
    assert learner.last_seq[c1.sender] == c1.seq
    # a plausible gap is still a gap; the actor's real chunks go on
    assert learner.ingest(dataclasses.replace(c3, seq=c1.seq + MAX_SEQ_JUMP))
    assert learner.counters.seq_gaps == MAX_SEQ_JUMP - 1
    # progress.csv counts each in its own unit: messages, missing chunks, restarts
    learner.ingest(dataclasses.replace(c1, incarnation=1))  # a restarted actor: from 1 again
    row = learner.progress_row(learner.progress_message({"malformed": 3}))
    assert row["dropped"] == 1 + 3  # the implausible chunk and three undecodable messages
    assert (row["seq_gaps"], row["actor_restarts"]) == (MAX_SEQ_JUMP - 1, 1)
    actor.close()


def _bad_weights(good: Weights) -> dict[str, Weights]:
    t = good.tensors
    first = next(iter(t))
    return {
        "unknown name": dataclasses.replace(
            good, policy_version=9, checksum="", tensors={**t, "actor.extra": t[first]}
        ),
        "missing name": dataclasses.replace(
            good, policy_version=9, checksum="", tensors={k: v for k, v in t.items() if k != first}
        ),
        "wrong shape": dataclasses.replace(
            good,
            policy_version=9,
            checksum="",
            tensors={**t, first: np.zeros((1, 2, 3), np.float32)},
        ),
        "wrong dtype": dataclasses.replace(
            good, policy_version=9, checksum="", tensors={**t, first: t[first].astype(np.int32)}
        ),
    }


def test_actor_and_evaluator_keep_their_weights_when_new_ones_do_not_fit(tmp_path) -> None:
    cfg = smoke(tmp_path)
    actor = Actor(cfg, 0)
    ev = Evaluator(cfg, ("cam_a",))
    learner = Learner(cfg, actor.spec)
    good = learner.weights_message()
    for role in (actor, ev):
        role.on_weights(good)
        before = {k: v.clone() for k, v in role.policy.tensors().items()}
        bad = _bad_weights(good)
        for w in bad.values():
            role.on_weights(w)  # no exception
        assert role.policy_version == good.policy_version
        assert role.refused.dropped == {"bad_tensors": len(bad)}
        after = role.policy.tensors()
        assert all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)
    # both still act
    actor.on_progress(learner.progress_message({}))
    assert chunks(actor, 1)[0].policy_version == good.policy_version
    ev.on_progress(learner.progress_message({}))
    assert ev.evaluate(episodes=1).policy_version == good.policy_version
    actor.close()
    ev.close()


BAD_FILES = {
    "bad.toml": ("seed = 1\nagent = = 2\n", ":2:9: invalid TOML"),
    "end.toml": ("[agent]\nthreads = [1,\n", ":3:1: invalid TOML"),
    "bad.json": ('{"seed": 1,\n "agent": }\n', ":2:11: invalid JSON"),
    "bad.yaml": ("seed: 1\nagent: [1,\n", ":3:1: invalid YAML"),
    "tab.yml": ("seed: 1\n\tagent: 2\n", ":2:1: invalid YAML"),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_a_config_file_that_does_not_parse_is_one_line_and_exit_2(tmp_path, name) -> None:
    text, where = BAD_FILES[name]
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=f"^{path}{where}"):
        load_config_file(path)
    r = CliRunner().invoke(app, ["config", "--preset", "smoke", "--config", str(path)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and where in lines[0] and name in lines[0], r.output
