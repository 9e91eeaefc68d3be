"""A learner killed between two checkpoints loses none of its actors' chunks: an actor keeps each
chunk until a checkpoint holds it (`Progress.checkpointed`), and when the learner is back it
resends what the learner lacks (`Progress.received`); the learner drops what it already has
(`duplicate_chunks`). Stream positions (incarnation, seq) tell a resent chunk from a restarted
actor. The learner and actor loops run in-process over the in-process bus (its liveliness tokens
are Zenoh's, in miniature); the cluster version with SIGKILL is tests/test_faults.py."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from actors.actor import Actor
from actors.spool import Spool
from actors.worker import ActorLoop, Outbox
from learner.core import Learner
from learner.worker import LearnerLoop
from mvd.config import RunConfig, preset
from protocol import encode
from protocol.messages import TransitionChunk, split_position, stream_position
from protocol.transport import InProcessBus, InProcessTransport


def smoke(tmp_path: Path) -> RunConfig:
    # checkpoints only when the test says; a budget past what the test steps
    return preset(
        "smoke",
        runs_dir=str(tmp_path),
        run_id="r",
        total_steps=10_000,
        learner={"checkpoint_every_s": 1e9, "init_steps": 10_000},
    )


def chunks(actor: Actor, n: int) -> list[TransitionChunk]:
    out: list[TransitionChunk] = []
    while len(out) < n:
        if (c := actor.step()) is not None:
            out.append(c)
    return out


def test_stream_positions_order_incarnations_before_seqs() -> None:
    assert stream_position(0, 7) == 7  # a first incarnation: the seq itself
    assert stream_position(1, 1) > stream_position(0, 2**32 - 1)
    assert split_position(stream_position(3, 12)) == (3, 12)


def test_the_learner_drops_duplicates_and_earlier_incarnations_and_counts_restarts(
    tmp_path: Path,
) -> None:
    cfg = smoke(tmp_path)
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    c1, c2, c3, c4 = chunks(actor, 4)
    assert learner.ingest(c1) and learner.ingest(c2)
    size = len(learner.replay)
    assert not learner.ingest(c1) and not learner.ingest(c2)  # resent: already here
    assert len(learner.replay) == size and learner.counters.duplicate_chunks == 2
    assert learner.counters.sender_restarts == 0  # a resend is not a restart
    assert learner.ingest(c4)  # c3 never came: one gap
    assert learner.counters.seq_gaps == 1
    # the actor process restarted (incarnation 1, seq from 1 again): its open episode goes
    again = dataclasses.replace(c1, incarnation=1)
    assert learner.ingest(again)
    assert (learner.counters.sender_restarts, learner.counters.seq_gaps) == (1, 1)
    assert not learner.ingest(c3)  # incarnation 0 is over: a late chunk of it is dropped
    late = dataclasses.replace(c2, incarnation=1, seq=4)  # chunks 2 and 3 of incarnation 1 lost
    assert learner.ingest(late) and learner.counters.seq_gaps == 3
    p = learner.progress_message({})
    assert p.received == {"actor0": stream_position(1, 4)}
    assert p.drops["duplicate_chunks"] == 3
    assert learner.progress_row(p)["dropped"] == 0  # duplicates are not dropped messages
    actor.close()


def test_an_actor_started_again_by_hand_continues_after_its_namesake(tmp_path: Path) -> None:
    """A second `mvd-cluster actor --index 0` (incarnation 0 again, as every actor of a resumed
    `up`) takes the incarnation after the one the learner has, before its first step: its
    chunks are not read as duplicates, and its episodes are new ones."""
    cfg = smoke(tmp_path)
    first = Actor(cfg, 0)
    first_frames = {c: f.copy() for c, f in first.obs.items() if c in first.cameras}
    learner = Learner(cfg, first.spec)
    for c in chunks(first, 3):
        learner.ingest(c)
    second = Actor(cfg, 0)
    assert all(np.array_equal(second.obs[c], f) for c, f in first_frames.items())  # the same
    second.on_progress(learner.progress_message({}))
    assert second.incarnation == 1
    # ...but not once it is the next incarnation: its episodes (goals) are its own, not a
    # replay of the first one's (a resumed run's actors replayed the same goals every `up`)
    assert not all(np.array_equal(second.obs[c], f) for c, f in first_frames.items())
    g1, g2 = first.policy.generator.get_state(), second.policy.generator.get_state()
    assert not torch.equal(g1, g2)  # nor its exploration noise
    (c,) = chunks(second, 1)
    assert (c.incarnation, c.seq) == (1, 1) and learner.ingest(c)
    assert learner.counters.sender_restarts == 1
    second.on_progress(learner.progress_message({}))  # after its first step: keeps its own
    assert second.incarnation == 1
    first.close()
    second.close()


def test_the_outbox_forgets_what_a_checkpoint_holds_and_is_bounded() -> None:
    box = Outbox(limit=4, max_bytes=10**6)
    for seq in range(1, 4):
        box.add(seq, b"x" * 10, sent=True)
    box.add(4, b"y" * 10, sent=False)  # the learner was away
    box.confirm(2)
    assert [e.position for e in box.entries] == [3, 4] and box.nbytes == 20
    box.confirm(9)  # an unsent chunk stays whatever the learner says
    assert [e.position for e in box.entries] == [4] and box.unsent() == 1
    for seq in range(5, 9):
        box.add(seq, b"z" * 10, sent=True)
    # the limit (4) forgets the oldest *sent* chunk first, never an unsent one while one is sent
    assert [e.position for e in box.entries] == [4, 6, 7, 8]
    assert (box.unconfirmed_dropped, box.dropped) == (1, 0)
    small = Outbox(limit=100, max_bytes=25)
    small.add(1, b"a" * 10, sent=False)
    small.add(2, b"b" * 10, sent=False)
    small.add(3, b"c" * 10, sent=False)  # 30 bytes > 25: the oldest unsent goes (lost)
    assert [e.position for e in small.entries] == [2, 3] and small.dropped == 1


@pytest.mark.timeout(120)
def test_a_learner_killed_after_a_checkpoint_resumes_with_every_chunk(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    bus = InProcessBus()
    learner_t = InProcessTransport(bus)
    loop = LearnerLoop(cfg, learner_t, progress_every_s=0.0, idle_s=0.0, done_wait_s=0.0)
    actor = ActorLoop(cfg, 0, InProcessTransport(bus), wait_s=0.0)

    def ingested(lp: LearnerLoop) -> int:
        return split_position(lp.learner.last_seq.get("actor0", 0))[1]

    def run(lp: LearnerLoop, until: int) -> None:
        for _ in range(10_000):
            if ingested(lp) >= until:
                return
            actor.tick()
            lp.tick()
        raise AssertionError(f"the learner ingested {ingested(lp)} chunks, not {until}")

    try:
        run(loop, 4)
        assert loop._checkpoint()  # the checkpoint holds chunks 1-4
        run(loop, 9)  # ...and the learner dies after 5 more, before its next checkpoint
        steps_at_kill = loop.learner.counters.env_steps
        assert len(actor.outbox.entries) >= 5  # not confirmed yet: kept
        learner_t.close()  # its liveliness token goes, nothing else runs: a SIGKILL
        actor.tick()  # sees the learner gone: no step while nobody ingests
        assert actor.watch.gone()
        loop.scalars.close()
        if loop.lock is not None:
            loop.lock.close()

        again = LearnerLoop(
            cfg, InProcessTransport(bus), progress_every_s=0.0, idle_s=0.0, done_wait_s=0.0
        )
        assert ingested(again) == 4  # resumed from the checkpoint
        run(again, 12)
        c = again.learner.counters
        assert c.seq_gaps == 0 and c.sender_restarts == 0  # chunks 5-9 came again
        assert actor.outbox.resent >= 5
        assert c.env_steps >= steps_at_kill
        # the replay holds every step once: as many transitions as env steps ingested
        assert len(again.learner.replay) == c.env_steps
        assert again._checkpoint()
        again.tick()
        actor.tick()  # the new checkpoint's progress: the actor forgets what it holds
        assert all(e.position > 12 for e in actor.outbox.entries)
        again.close()
    finally:
        actor.close()


def test_the_spool_keeps_chunks_on_disk_and_sets_aside_what_does_not_read(tmp_path: Path) -> None:
    cfg = smoke(tmp_path)
    actor = Actor(cfg, 0)
    c1, c2, c3 = chunks(actor, 3)
    spool = Spool(tmp_path / "spool" / "actor0")
    box = Outbox(limit=100, max_bytes=10**6, spool=spool)
    for c, sent in ((c1, True), (c2, True), (c3, False)):
        box.add(c.position, encode(c), sent=sent)
    box.confirm(c1.position)  # in a checkpoint: its file goes too
    (spool.folder / f"{stream_position(0, 99):020d}.chunk").write_bytes(b"not a chunk")
    (spool.folder / "00000000000000000100.tmp").write_bytes(b"half")  # an unfinished write
    again = Outbox(limit=100, max_bytes=10**6, spool=Spool(spool.folder))
    assert again.restore() == 0  # the newest incarnation among them
    assert [e.position for e in again.entries] == [c2.position, c3.position]
    assert again.unsent() == 2 and again.restored == 2  # sent again: the learner drops dups
    assert again.spool is not None and again.spool.unreadable == 1
    assert sorted(p.suffix for p in spool.folder.iterdir()) == [".chunk", ".chunk", ".corrupt"]
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    broken = Outbox(limit=10, max_bytes=10**6, spool=Spool(blocked / "spool"))
    broken.add(c1.position, encode(c1), sent=True)  # cannot be written: kept in memory
    assert broken.spool is not None and broken.spool.errors >= 1 and len(broken.entries) == 1


@pytest.mark.timeout(120)
@pytest.mark.parametrize("spool", ["run folder", "own disk", "off"])
def test_an_actor_killed_with_a_learner_that_lost_its_chunks_loses_none_with_its_spool(
    tmp_path: Path, spool: str
) -> None:
    """The double fault of the chaos schedule: the learner dies after its checkpoint, and the
    actor holding what that checkpoint lacks dies too (SIGKILL: nothing of it runs again).
    With the spool (in the run folder, or `actor.spool_dir`) its successor sends those chunks
    first; without, they are gone."""
    base = smoke(tmp_path)
    own = tmp_path / "actor-host-disk"
    actor_cfg = dataclasses.replace(
        base.actor, spool=spool != "off", spool_dir=str(own) if spool == "own disk" else ""
    )
    cfg = dataclasses.replace(base, actor=actor_cfg)
    bus = InProcessBus()
    learner_t = InProcessTransport(bus)
    loop = LearnerLoop(cfg, learner_t, progress_every_s=0.0, idle_s=0.0, done_wait_s=0.0)
    actor = ActorLoop(cfg, 0, InProcessTransport(bus), wait_s=0.0)

    def ingested(lp: LearnerLoop) -> int:
        return split_position(lp.learner.last_seq.get("actor0", 0))[1]

    for _ in range(10_000):
        if ingested(loop) >= 9:
            break
        actor.tick()
        loop.tick()
        if ingested(loop) == 4 and not any(loop.path.glob("checkpoints/*.pt")):
            assert loop._checkpoint()  # holds chunks 1-4
    stepped = actor.actor.env_steps - len(actor.actor._actions)  # in chunks, not the open one
    learner_t.close()
    loop.scalars.close()
    if loop.lock is not None:
        loop.lock.close()
    actor.transport.close()  # the actor dies: its outbox with it
    again = LearnerLoop(
        cfg, InProcessTransport(bus), progress_every_s=0.0, idle_s=0.0, done_wait_s=0.0
    )
    successor = ActorLoop(cfg, 0, InProcessTransport(bus), wait_s=0.0)
    try:
        for _ in range(2_000):
            successor.tick()
            again.tick()
            if again.learner.counters.sender_restarts:
                break
        c = again.learner.counters
        assert c.sender_restarts == 1  # the successor's own chunks began
        if spool != "off":
            assert successor.outbox.restored >= 5
            assert c.seq_gaps == 0 and c.env_steps >= stepped, (c, stepped)
            where = own / "r" if spool == "own disk" else tmp_path / "r" / "spool"
            assert successor.outbox.spool is not None
            assert successor.outbox.spool.folder == where / "actor0"
        else:
            assert successor.outbox.restored == 0 and c.env_steps < stepped
        again.close()
    finally:
        successor.close()
