"""No env step lost across a learner restart (issue 17): an actor notices the learner's
liveliness token go, stops stepping, holds what it has not sent, and sends the next learner
every chunk after the newest it reports having (`Progress.received`), those lost in flight
included. Real Zenoh on 127.0.0.1: the test plays the learner (a router session with the
learner's token, a chunk subscription and progress), closes it and opens another on the port.
The resume from a checkpoint (what `received` then says): tests/test_resend.py."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import pytest
from protocol_helpers import free_port, wait_until

from actors.actor import Actor
from actors.worker import run_actor
from learner.core import Learner
from mvd.config import NetworkConfig, RunConfig, preset
from protocol import ZenohSettings, ZenohTransport, decode, encode, keys
from protocol.messages import Progress, TransitionChunk

pytestmark = pytest.mark.timeout(120)


def smoke(tmp_path: Path, port: int) -> RunConfig:
    net = NetworkConfig(listen=(f"tcp/127.0.0.1:{port}",))
    return preset("smoke", runs_dir=str(tmp_path), total_steps=10**6, network=net)


class FakeLearner:
    """A learner's session as the actors see it: token, chunk subscription, progress."""

    def __init__(self, cfg: RunConfig, progress: Progress) -> None:
        ep = cfg.network.listen[0]
        self.t = ZenohTransport(ZenohSettings(mode="router", listen=(ep,)))
        self.chunks = self.t.subscribe(keys.transitions_all_key(cfg.run_id), maxsize=100_000)
        self.token = self.t.declare_token(keys.alive_key(cfg.run_id, "learner", "learner"))
        self.stop = threading.Event()
        key = keys.progress_key(cfg.run_id)
        self.beat = threading.Thread(target=self._progress, args=(key, progress), daemon=True)
        self.beat.start()

    def _progress(self, key: str, p: Progress) -> None:
        while not self.stop.wait(0.1):
            self.t.publish(key, encode(p))

    def seqs(self) -> list[int]:
        out = []
        for s in self.chunks.drain():
            msg = decode(s.payload)
            assert isinstance(msg, TransitionChunk)
            out.append(msg.seq)
        return out

    def close(self) -> None:
        self.stop.set()
        self.beat.join(5)
        self.t.close()


def test_an_actor_holds_its_chunks_while_the_learner_is_gone(tmp_path: Path) -> None:
    port = free_port()
    cfg = smoke(tmp_path, port)
    p = Learner(cfg, Actor(cfg, 0).spec).progress_message({})
    p = dataclasses.replace(p, allowed_env_steps=10**6, actors_should_pause=False)
    first = FakeLearner(cfg, p)
    client = ZenohTransport(ZenohSettings(mode="client", connect=cfg.network.listen))
    stop = threading.Event()
    out: list[Actor] = []
    t = threading.Thread(target=lambda: out.append(run_actor(cfg, 0, client, stop)))
    t.start()
    second = None
    try:
        assert wait_until(lambda: len(first.chunks) >= 5, 30)
        first.close()  # the learner goes (its token with it)
        time.sleep(2.0)
        got_first = first.seqs()
        # the next learner has what the first ingested (a frozen or cut-off learner back)
        second = FakeLearner(cfg, dataclasses.replace(p, received={"actor0": got_first[-1]}))
        assert wait_until(lambda: len(second.chunks) >= 5, 30)
        stop.set()
        t.join(30)
        time.sleep(0.5)
        got_second = second.seqs()
    finally:
        stop.set()
        t.join(30)
        if second is not None:
            second.close()
        client.close()
    assert not t.is_alive()
    actor = out[0]
    # in order, none missing: the chunks that died in the first learner's sockets were resent
    # to the second, which reported having everything before them; the actor did not step
    # while no learner was there (2 s: some 100 chunks of the smoke task). On a loaded machine
    # the first learner's loss can reach the actor after it sent a held chunk to the second
    # one: that chunk goes again with the resend (a real learner drops it as a duplicate), so
    # a held chunk may come twice, in order, never more
    assert got_first == list(range(1, len(got_first) + 1))
    want = list(range(got_first[-1] + 1, actor.seq + 1))
    assert sorted(set(got_second)) == want and got_second == sorted(got_second), got_second
    assert all(got_second.count(s) <= 2 for s in want) and len(got_second) <= len(want) + 5
