"""The learner's policy lag in updates: from the broadcast of a chunk's acting weights to its
ingest, random-action chunks (the run's first init_steps) left out."""

from __future__ import annotations

from actors.actor import Actor
from learner.core import Learner
from mvd.config import preset


def test_lag_in_updates_is_bounded_by_weights_every_plus_a_chunk(tmp_path) -> None:
    every, chunk_steps = 5, 4
    cfg = preset(
        "smoke",
        runs_dir=str(tmp_path),
        total_steps=260,
        actor={"chunk_steps": chunk_steps},
        learner={"init_steps": 100, "weights_every": every, "max_ahead": 20},
    )
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    actor.on_weights(learner.weights_message())  # version 1 at 0 updates, as the worker does
    while not learner.done:
        actor.on_progress(learner.progress_message({}))
        if not actor.paused():
            chunk = actor.step()
            if chunk is not None:
                learner.ingest(chunk)
        if learner.counters.env_steps < cfg.learner.init_steps:
            assert not learner.lags_updates  # random actions are never stale
        while learner.maybe_update() is not None:
            if learner.weights_due():
                actor.on_weights(learner.weights_message())
    lags = list(learner.lags_updates)
    assert len(lags) == len(learner.lags) > 0
    # the weights are at most every - 1 updates old when a chunk starts; the learner then runs
    # at most chunk_steps updates (UTD 1) before the chunk arrives
    assert min(lags) >= 0 and max(lags) <= every - 1 + chunk_steps
    row = learner.progress_row(learner.progress_message({}))
    assert row["policy_lag_updates_max"] == max(lags)
    actor.close()
