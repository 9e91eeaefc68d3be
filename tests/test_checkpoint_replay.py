"""Checkpoints carry the replay: a stopped and resumed learner is the uninterrupted one.

The learner is driven in-process as `deploy/serial.py` drives it, with chunks from real
`actors.actor.Actor`s (random actions, so that both runs see the same data), through the wire
codec like every chunk in the cluster.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from actors.actor import Actor
from learner.core import Learner
from mvd.checkpoint import (
    CheckpointError,
    NoReadableCheckpointError,
    corrupt_checkpoints,
    list_checkpoints,
    load_checkpoint,
    load_latest,
    save_checkpoint,
)
from mvd.config import RunConfig, preset
from protocol import decode, encode
from protocol.messages import TransitionChunk

# chunks of 7 steps in 20-step episodes: a checkpoint falls mid-episode for both actors
OVERRIDES = {"actor": {"chunk_steps": 7}, "learner": {"init_steps": 60, "keep_checkpoints": 2}}


def smoke(tmp_path: Path, **over: object) -> RunConfig:
    return preset("smoke", runs_dir=str(tmp_path), **{**OVERRIDES, **over})


def actor_chunks(cfg: RunConfig, n: int) -> list[TransitionChunk]:
    """n chunks of two interleaved actors, encoded and decoded as on the wire."""
    actors = [Actor(cfg, k) for k in range(2)]
    out: list[TransitionChunk] = []
    while len(out) < n:
        for a in actors:
            c = a.step()
            if c is not None:
                out.append(decode(encode(c), expect=TransitionChunk))
    for a in actors:
        a.close()
    return out[:n]


def drive(learner: Learner, chunks: list[TransitionChunk]) -> None:
    for c in chunks:
        learner.ingest(c)
        while learner.may_update():
            learner.maybe_update()


def parameters(learner: Learner) -> dict[str, torch.Tensor]:
    mods = learner.agent.state.modules()
    return {f"{m}.{k}": v.clone() for m, mod in mods.items() for k, v in mod.state_dict().items()}


def assert_replays_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k]), k


def test_a_resumed_learner_continues_bitwise_as_the_uninterrupted_one(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    chunks = actor_chunks(cfg, 40)
    spec = Actor(cfg, 0).spec
    k = 23  # stop here

    a = Learner(cfg, spec)
    drive(a, chunks[:k])
    replay_at_stop = a.replay.state_dict()
    assert a.counters.updates > 0 and not replay_at_stop["stream_ints"][:, 3].all()  # mid-episode
    state_at_stop = a.state_dict()
    path = a.save_checkpoint(tmp_path / "ckpt")
    drive(a, chunks[k:])  # the uninterrupted run

    b = Learner(cfg, spec)
    assert b.resume(tmp_path / "ckpt") == path
    assert_replays_equal(b.replay.state_dict(), replay_at_stop)
    resumed = b.state_dict()
    for key in ("counters", "limiter", "sample_rng", "last_seq", "acting_version", "lags"):
        assert resumed[key] == state_at_stop[key], key
    assert resumed["last_seq"] == {c.sender: c.seq for c in chunks[:k]}
    for gen in ("update", "act"):
        assert torch.equal(resumed["agent"]["rng"][gen], state_at_stop["agent"]["rng"][gen])
    assert resumed["agent"]["step"] == state_at_stop["agent"]["step"]

    updates_before, params_at_stop = b.counters.updates, parameters(b)
    drive(b, chunks[k:])
    assert b.counters.updates - updates_before >= 20  # the next N updates
    assert b.counters == a.counters
    pa, pb = parameters(a), parameters(b)
    assert pa.keys() == pb.keys()
    for name in pa:
        assert torch.equal(pa[name], pb[name]), name
    assert not all(torch.equal(pb[n], params_at_stop[n]) for n in pb)  # and they did train
    assert torch.equal(a.agent.state.log_alpha, b.agent.state.log_alpha)
    assert_replays_equal(a.replay.state_dict(), b.replay.state_dict())


def test_sequence_gaps_are_counted_across_a_restart(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    chunks = actor_chunks(cfg, 12)
    spec = Actor(cfg, 0).spec
    a = Learner(cfg, spec)
    drive(a, chunks[:8])
    a.save_checkpoint(tmp_path / "ckpt")
    b = Learner(cfg, spec)
    b.resume(tmp_path / "ckpt")
    lost = chunks[8]  # sent while the learner was down
    drive(b, [c for c in chunks[8:] if c is not lost])
    assert b.counters.seq_gaps == 1 and b.counters.sender_restarts == 0


def test_a_checkpoint_is_a_pt_and_a_replay_and_pruning_removes_both(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    learner = Learner(cfg, Actor(cfg, 0).spec)
    folder = tmp_path / "ckpt"
    for c in actor_chunks(cfg, 6):
        learner.ingest(c)
        learner.counters.updates += 1  # a new checkpoint name each time, no training needed
        learner.save_checkpoint(folder)
    # a crash between the replay's rename and the .pt's leaves an orphan: pruned as well
    (folder / "learner-0000000099.0123456789abcdef.replay").write_bytes(b"orphan")
    learner.save_checkpoint(folder)  # same update count: the replaced replay goes too
    pts = list_checkpoints(folder)
    assert [p.name for p in pts] == ["learner-0000000005.pt", "learner-0000000006.pt"]
    replays = sorted(p.name for p in folder.glob("*.replay"))
    named = sorted(load_checkpoint(p)["replay"]["file"] for p in pts)
    assert replays == named and all(n.startswith(p.stem) for n, p in zip(named, pts, strict=True))
    assert sorted(p.name for p in folder.iterdir()) == sorted([*replays, *(p.name for p in pts)])


@pytest.mark.parametrize("damage", ["missing", "truncated", "flipped"])
def test_a_damaged_replay_falls_back_to_the_previous_checkpoint(
    tmp_path: Path, damage: str
) -> None:
    cfg = smoke(tmp_path)
    spec = Actor(cfg, 0).spec
    learner = Learner(cfg, spec)
    folder = tmp_path / "ckpt"
    chunks = actor_chunks(cfg, 6)
    drive(learner, chunks[:3])
    learner.counters.updates = 1
    older = learner.save_checkpoint(folder)
    replay_then = learner.replay.state_dict()
    drive(learner, chunks[3:])
    learner.counters.updates = 2
    newest = learner.save_checkpoint(folder)
    assert newest is not None
    replay = folder / load_checkpoint(newest)["replay"]["file"]
    if damage == "missing":
        replay.unlink()
    elif damage == "truncated":
        replay.write_bytes(replay.read_bytes()[:-100])
    else:
        data = bytearray(replay.read_bytes())
        data[len(data) // 2] ^= 0xFF
        replay.write_bytes(bytes(data))
    said: list[str] = []
    fresh = Learner(cfg, spec)
    assert fresh.resume(folder, log=said.append) == older
    assert str(replay) in said[0] and "falling back to the previous checkpoint" in said[0]
    assert_replays_equal(fresh.replay.state_dict(), replay_then)
    assert fresh.counters.updates == 1
    # reading the .pt alone (policy server, saliency) neither needs nor checks the replay
    found = load_latest(folder)
    assert found is not None and found[0] == newest


def test_save_replay_false_writes_no_replay_and_resumes_empty(tmp_path: Path) -> None:
    cfg = smoke(tmp_path, learner={**OVERRIDES["learner"], "save_replay": False})
    spec = Actor(cfg, 0).spec
    learner = Learner(cfg, spec)
    drive(learner, actor_chunks(cfg, 20))
    path = learner.save_checkpoint(tmp_path / "ckpt")
    assert path is not None
    assert [p.name for p in (tmp_path / "ckpt").iterdir()] == [path.name]
    assert "replay" not in load_checkpoint(path)
    said: list[str] = []
    fresh = Learner(cfg, spec)
    assert fresh.resume(tmp_path / "ckpt", log=said.append) == path
    refill_until = learner.counters.env_steps + cfg.learner.init_steps
    assert len(fresh.replay) == 0
    assert fresh.counters == dataclasses.replace(learner.counters, refill_until=refill_until)
    assert "carries no replay" in said[0] and f"no update before {refill_until:,}" in said[1]
    # the replay refills with init_steps of the policy's own steps before the next update (not
    # training at once on the first batch of 128 that comes in)
    assert fresh.allowed_env_steps() >= refill_until + cfg.learner.max_ahead
    updates = fresh.counters.updates
    for c in actor_chunks(cfg, 40):  # actors restarted since: a new incarnation
        assert fresh.ingest(dataclasses.replace(c, incarnation=1))
        if fresh.counters.env_steps < refill_until:
            assert not fresh.may_update()
        while fresh.may_update():
            fresh.maybe_update()
    assert fresh.counters.env_steps >= refill_until and fresh.counters.updates > updates
    # the refill mark survives a checkpoint taken during the refill
    again = Learner(cfg, spec)
    again.load_state_dict(fresh.state_dict())
    assert again.counters.refill_until == refill_until


def test_a_replay_file_is_checked_and_never_unpickled(tmp_path: Path) -> None:
    from mvd.checkpoint import read_arrays, write_replay

    arrays = {
        "a": np.arange(12, dtype=np.int64).reshape(3, 4),
        "s": np.array(["cam_a", "b"]),
        "e": np.zeros((0, 5), np.int64),
        "flags": np.array([True, False]),
    }
    file = tmp_path / "x.replay"
    with file.open("wb") as f:
        write_replay(f, arrays)
    back = read_arrays(file)
    assert_replays_equal({k: np.asarray(v) for k, v in back.items()}, arrays)
    with file.open("wb") as f, pytest.raises(ValueError, match="cannot be stored"):
        write_replay(f, {"o": np.array([{}], dtype=object)})
    file.write_bytes(b"not a replay file at all")
    with pytest.raises(CheckpointError, match="unreadable"):
        read_arrays(file)


def test_a_replay_load_that_fails_midway_leaves_the_buffer_empty(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    spec = Actor(cfg, 0).spec
    chunks = actor_chunks(cfg, 6)
    source, target = Learner(cfg, spec), Learner(cfg, spec)
    drive(source, chunks)
    drive(target, chunks[:2])  # data of its own, to be replaced
    state = source.replay.state_dict()
    short = {**state, "frames_1": iter([state["frames_1"][:3]])}  # a block stream cut short
    with pytest.raises(ValueError, match="frames_1"):
        target.replay.load_state_dict(short)
    assert len(target.replay) == 0 and len(target.replay.state_dict()["frames_0"]) == 0
    target.replay.load_state_dict(state)  # and usable: a good state loads into it
    assert_replays_equal(target.replay.state_dict(), state)


# -- never losing the good one (issue 17) ------------------------------------------------------


def _tiny(updates: int) -> dict[str, object]:
    return {"counters": {"updates": updates}, "agent": {"w": torch.full((3,), float(updates))}}


def test_pruning_never_deletes_the_good_checkpoint_for_a_corrupt_or_higher_numbered_one(
    tmp_path: Path,
) -> None:
    said: list[str] = []
    save_checkpoint(tmp_path, 1, _tiny(1), keep=1, log=said.append)
    # garbage that sorts after every real checkpoint (the issue: pruned by name, it survived)
    (tmp_path / "learner-9999999999.pt").write_bytes(b"not a checkpoint")
    newest = save_checkpoint(tmp_path, 2, _tiny(2), keep=1, log=said.append)
    assert list_checkpoints(tmp_path) == [newest]
    assert corrupt_checkpoints(tmp_path) == [tmp_path / "learner-9999999999.pt.corrupt"]
    assert any("moved aside as learner-9999999999.pt.corrupt" in m for m in said)
    found = load_latest(tmp_path)
    assert found is not None and found[0] == newest


def test_a_corrupt_older_checkpoint_is_moved_aside_not_counted(tmp_path: Path) -> None:
    first = save_checkpoint(tmp_path, 1, _tiny(1), keep=2)
    save_checkpoint(tmp_path, 2, _tiny(2), keep=2)
    (tmp_path / "learner-0000000002.pt").write_bytes(b"\0" * 50)  # corrupt after the fact
    third = save_checkpoint(tmp_path, 3, _tiny(3), keep=2, log=lambda _m: None)
    assert list_checkpoints(tmp_path) == [first, third]  # two readable kept, corrupt aside
    assert [p.name for p in corrupt_checkpoints(tmp_path)] == ["learner-0000000002.pt.corrupt"]


def test_a_write_error_removes_the_tmp_keeps_everything_and_training_retries(
    tmp_path: Path,
) -> None:
    cfg = smoke(tmp_path)
    learner = Learner(cfg, Actor(cfg, 0).spec)
    drive(learner, actor_chunks(cfg, 4))
    folder = tmp_path / "ckpt"
    learner.counters.updates = 1
    good = learner.save_checkpoint(folder)
    before = sorted((p.name, p.read_bytes()) for p in folder.iterdir())

    class DiskFull:
        def __init__(self, path: Path) -> None:
            self.f = path.open("wb")

        def __enter__(self) -> DiskFull:
            return self

        def __exit__(self, *exc: object) -> None:
            self.f.close()

        def write(self, b: object) -> int:
            self.f.write(b"partial")
            raise OSError(28, "No space left on device")

        def flush(self) -> None: ...

        def fileno(self) -> int:
            return self.f.fileno()

    said: list[str] = []
    learner.counters.updates = 2
    assert learner.save_checkpoint(folder, report=said.append, opener=DiskFull) is None
    assert "No space left on device" in said[0] and "older checkpoints kept" in said[0]
    assert sorted((p.name, p.read_bytes()) for p in folder.iterdir()) == before  # no .tmp
    drops = learner.progress_message({}).drops
    assert drops["checkpoint_write_errors"] == 1
    learner.counters.updates = 3  # the disk has room again: the next save works
    newer = learner.save_checkpoint(folder)
    assert newer is not None and list_checkpoints(folder) == [good, newer]


def test_no_readable_checkpoint_refuses_to_start_over_unless_fresh(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    spec = Actor(cfg, 0).spec
    learner = Learner(cfg, spec)
    drive(learner, actor_chunks(cfg, 3))
    folder = tmp_path / "ckpt"
    for u in (1, 2):
        learner.counters.updates = u
        path = learner.save_checkpoint(folder)
        assert path is not None
        path.write_bytes(path.read_bytes()[:200])  # both truncated
    said: list[str] = []
    with pytest.raises(NoReadableCheckpointError, match="refusing to start the run over"):
        Learner(cfg, spec).resume(folder, log=said.append)
    # the second save already moved the first aside (it no longer read back): one line here
    assert len(said) == 1 and "moved aside" in said[0]
    assert list_checkpoints(folder) == [] and len(corrupt_checkpoints(folder)) == 2
    with pytest.raises(NoReadableCheckpointError):  # a restart refuses again: nothing was lost
        Learner(cfg, spec).resume(folder, log=said.append)
    fresh = Learner(cfg, spec)
    assert fresh.resume(folder, log=said.append, fresh=True) is None
    assert "starting over from 0 (fresh)" in fresh.resume_report[-1]
    assert fresh.counters.updates == 0


def test_a_checkpoint_whose_replay_is_gone_resumes_with_an_empty_replay(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    spec = Actor(cfg, 0).spec
    learner = Learner(cfg, spec)
    drive(learner, actor_chunks(cfg, 3))
    learner.counters.updates = 7
    path = learner.save_checkpoint(tmp_path / "ckpt")
    assert path is not None
    (tmp_path / "ckpt" / load_checkpoint(path)["replay"]["file"]).write_bytes(b"x")
    b = Learner(cfg, spec)
    assert b.resume(tmp_path / "ckpt", log=lambda _m: None) == path
    assert b.counters.updates == 7 and len(b.replay) == 0
    assert any("resuming with an empty one" in m for m in b.resume_report)


def test_an_old_checkpoint_without_the_newer_keys_still_resumes(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    spec = Actor(cfg, 0).spec
    learner = Learner(cfg, spec)
    drive(learner, actor_chunks(cfg, 4))
    path = learner.save_checkpoint(tmp_path / "ckpt")
    assert path is not None
    state = load_checkpoint(path)
    for k in ("last_seq", "acting_version", "lags"):  # what older checkpoints lack
        state.pop(k)
    torch.save(state, path)
    b = Learner(cfg, spec)
    assert b.resume(tmp_path / "ckpt") == path
    assert b.counters == learner.counters and b.last_seq == {}
