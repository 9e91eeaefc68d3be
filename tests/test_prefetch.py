"""The learner's batch prefetch (`learner.prefetch`, for a GPU: the next batch drawn and copied
while the device computes the update) changes no number: tested on the CPU, where 'on' runs
the same draws one update early."""

from __future__ import annotations

from pathlib import Path

import torch

from actors.actor import Actor
from learner.core import Learner
from mvd.config import RunConfig, preset
from mvd.envs import obs_spec_of
from protocol.messages import TransitionChunk


def config(tmp_path: Path, prefetch: str) -> RunConfig:
    return preset("smoke", runs_dir=str(tmp_path), learner={"init_steps": 20, "prefetch": prefetch})


def chunks(cfg: RunConfig, n: int = 12) -> list[TransitionChunk]:
    actor = Actor(cfg, 0)
    out: list[TransitionChunk] = []
    while len(out) < n:
        c = actor.step()
        if c is not None:
            out.append(c)
    actor.close()
    return out


def learner_with(cfg: RunConfig, data: list[TransitionChunk]) -> Learner:
    learner = Learner(cfg, obs_spec_of(cfg.env))
    for c in data:
        assert learner.ingest(c)
    return learner


def params(learner: Learner) -> list[torch.Tensor]:
    mods = learner.agent.state.modules()
    return [p.detach().clone() for name in sorted(mods) for p in mods[name].parameters()]


def updates(learner: Learner, n: int) -> None:
    for _ in range(n):
        assert learner.maybe_update() is not None


def test_auto_prefetches_only_on_a_gpu(tmp_path: Path) -> None:
    for prefetch, on in (("auto", False), ("on", True)):
        cfg = config(tmp_path, prefetch)
        assert Learner(cfg, obs_spec_of(cfg.env)).prefetch is on


def test_prefetched_batches_are_the_batches_drawn_without_prefetch(tmp_path: Path) -> None:
    data = chunks(config(tmp_path, "off"))
    off = learner_with(config(tmp_path, "off"), data)
    on = learner_with(config(tmp_path, "on"), data)
    updates(off, 25)
    updates(on, 25)
    assert on.batch_waiting and not off.batch_waiting  # the 26th batch is waiting
    for a, b in zip(params(off), params(on), strict=True):
        assert torch.equal(a, b)
    # a checkpoint taken with a batch waiting resumes exactly: it holds the generator from
    # before that draw, so the resumed learner draws the same batch again
    state = on.state_dict()
    resumed = learner_with(config(tmp_path, "off"), data)
    resumed.load_state_dict(state)
    updates(off, 10)
    updates(resumed, 10)
    for a, b in zip(params(off), params(resumed), strict=True):
        assert torch.equal(a, b)
