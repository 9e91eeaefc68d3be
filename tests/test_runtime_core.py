"""The runtime's role objects stepped in one process: rate limiter, learner, actor, evaluator."""

from __future__ import annotations

import numpy as np
import pytest

from actors.actor import Actor
from actors.evaluator import Evaluator
from learner.core import Learner
from learner.rate_limiter import RateLimiter
from mvd.config import RunConfig, preset
from protocol import decode, encode
from protocol.messages import TransitionChunk, Weights


def smoke(**over: object) -> RunConfig:
    return preset("smoke", **over)


def test_rate_limiter_targets_the_ratio_after_init_steps() -> None:
    rl = RateLimiter(ratio=0.5, init_steps=100, max_ahead=10)
    assert rl.target_updates(99) == 0 and rl.target_updates(100) == 0
    assert rl.target_updates(110) == 5
    assert rl.may_update(110, 4) and not rl.may_update(110, 5)
    # actors may run max_ahead env steps beyond what the updates so far have consumed
    assert rl.allowed_env_steps(5) == 100 + 10 + 10
    assert rl.utd(120, 10) == pytest.approx(0.5)


def test_slow_learner_pauses_the_actor_and_data_starved_learner_waits(tmp_path) -> None:
    cfg = smoke(runs_dir=str(tmp_path), learner={"init_steps": 20, "max_ahead": 10})
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    actor.on_weights(decode(encode(learner.weights_message()), expect=Weights))
    # the learner never updates: the actor must stop at init_steps + max_ahead
    for _ in range(200):
        actor.on_progress(learner.progress_message({}))
        if actor.paused():
            break
        chunk = actor.step()
        if chunk is not None:
            learner.ingest(chunk)
    assert actor.paused()
    assert learner.counters.env_steps <= 20 + 10 + cfg.actor.chunk_steps
    assert learner.may_update()  # it has data it has not trained on
    # now the learner catches up; then it is data-starved and must wait
    while learner.may_update():
        learner.maybe_update()
    assert learner.counters.updates == learner.limiter.target_updates(learner.counters.env_steps)
    assert not learner.may_update()
    actor.on_progress(learner.progress_message({}))
    assert not actor.paused()
    actor.close()


def test_chunks_carry_each_frame_once_and_rebuild_in_replay(tmp_path) -> None:
    cfg = smoke(runs_dir=str(tmp_path))
    actor = Actor(cfg, 0)
    chunks: list[TransitionChunk] = []
    while len(chunks) < 5:
        c = actor.step()
        if c is not None:
            chunks.append(decode(encode(c), expect=TransitionChunk))
    steps = sum(c.steps for c in chunks)
    frames = sum(next(iter(c.frames.values())).shape[0] for c in chunks)
    episodes_started = sum(c.first_step == 0 for c in chunks)
    assert frames == steps + episodes_started
    learner = Learner(cfg, actor.spec)
    for c in chunks:
        learner.ingest(c)
    assert len(learner.replay) == steps and learner.counters.seq_gaps == 0
    actor.close()


def test_evaluator_uses_only_its_cameras_and_reports_success(tmp_path) -> None:
    cfg = smoke(runs_dir=str(tmp_path))
    ev = Evaluator(cfg, ("cam_b",))
    assert set(ev.env.observation_space.spaces) - {"proprio"} == {"cam_b"}
    learner = Learner(cfg, Actor(cfg, 0).spec)
    ev.on_weights(learner.weights_message())
    ev.on_progress(learner.progress_message({}))
    assert ev.due()
    r = ev.evaluate(episodes=2)
    assert r.camera_set == "cam_b" and r.cameras == ("cam_b",)
    assert 0.0 <= r.success_rate <= 1.0 and np.isfinite(r.mean_return)
    assert not ev.due()  # next one at the next multiple of eval_every
    ev.close()


class _PlayedError(Exception):
    def __init__(self, base_seed: int) -> None:
        self.base_seed = base_seed


def test_evaluations_at_one_schedule_slot_play_the_same_goals(tmp_path) -> None:
    """Paired evaluations: every camera set's evaluator, and a new evaluator process (a resumed
    run, its evaluation count back at 0), play the same episode seeds at the same slot of the
    schedule (eval_every 200: steps 0-199 one slot); the next slot new ones."""
    import dataclasses

    cfg = smoke(runs_dir=str(tmp_path))
    assert cfg.evaluator.eval_every == 200
    learner = Learner(cfg, Actor(cfg, 0).spec)

    def played(ev: Evaluator, step: int) -> int:
        ev.on_progress(dataclasses.replace(learner.progress_message({}), env_steps=step))
        with pytest.raises(_PlayedError) as got:
            ev.evaluate(episodes=2)
        return got.value.base_seed

    runs = {}
    for name, cams in (("a", ("cam_a",)), ("b", ("cam_b",)), ("a again", ("cam_a",))):
        ev = Evaluator(cfg, cams)

        def fake_play(n: int, base_seed: int, **_: object) -> None:
            raise _PlayedError(base_seed)

        ev.play = fake_play  # type: ignore[assignment]
        ev.on_weights(learner.weights_message())
        runs[name] = [played(ev, step) for step in (0, 130, 200, 450)]
        ev.close()
    assert runs["a"] == runs["b"] == runs["a again"]
    s0, s130, s200, s450 = runs["a"]
    assert s0 == s130 and len({s0, s200, s450}) == 3


def test_a_resumed_evaluator_goes_on_with_the_schedule_of_its_eval_csv(tmp_path) -> None:
    """A new evaluator process of a resumed run does not evaluate the resume step when its slot
    is on record in eval.csv (eval_every 200): only its own rows count (name, camera set, fail
    schedule), only those up to the learner's step (a resume from an older checkpoint), and
    none when the run is back at step 0 (started over in its folder)."""
    import dataclasses

    from actors.evaluator import eval_row
    from mvd.runlog import EVAL_COLUMNS, CsvLog

    cfg = smoke(runs_dir=str(tmp_path))
    learner = Learner(cfg, Actor(cfg, 0).spec)

    def at(step: int):
        return dataclasses.replace(learner.progress_message({}), env_steps=step)

    log = CsvLog(tmp_path / "eval.csv", EVAL_COLUMNS)
    first = Evaluator(cfg, ("cam_a",))
    first.on_weights(learner.weights_message())
    for step in (0, 200):  # the first process: two evaluations on the schedule
        first.on_progress(at(step))
        log.append(eval_row(first.evaluate(episodes=1)))
    first.close()
    other = dataclasses.replace(first.result(_one_episode(), 400, 0.0), sender="eval-cam_a-x")
    log.append(eval_row(other))  # another evaluator's row at 400: not this one's
    log.append({"env_step": "?", "camera_set": "cam_a", "evaluator": "eval-cam_a@1"})
    rows = log.read()

    def resumed(step: int, **kw: object) -> Evaluator:
        ev = Evaluator(cfg, ("cam_a",), past=rows, **kw)  # type: ignore[arg-type]
        ev.on_weights(learner.weights_message())
        ev.on_progress(at(step))
        return ev

    def due_at(ev: Evaluator, *steps: int) -> list[bool]:
        out = []
        for step in steps:
            ev.on_progress(at(step))
            out.append(ev.due())
        ev.close()
        return out

    # slot 200 evaluated before the resume; slot 400 (another evaluator's row) is not
    assert due_at(resumed(250), 250, 399, 400) == [False, False, True]
    ev = resumed(450)
    assert ev.evaluations == 2 and due_at(ev, 450) == [True]  # slot 400: at the resume step
    # resumed from an older checkpoint (150): the row at 200 is of steps trained again
    assert due_at(resumed(150), 150, 199, 200) == [False, False, True]
    assert due_at(resumed(0), 0) == [True]  # started over: the old rows are another run's
    assert due_at(resumed(250, fail_schedule="cam_a@2"), 250) == [True]  # another schedule
    fresh = Evaluator(cfg, ("cam_a",))  # no past (a joined evaluator): due at once
    fresh.on_weights(learner.weights_message())
    assert due_at(fresh, 250) == [True]


def test_an_unreadable_eval_csv_leaves_the_evaluator_running_on_a_new_schedule(tmp_path) -> None:
    from actors.worker import EvaluatorLoop
    from protocol import InProcessTransport, keys

    cfg = smoke(runs_dir=str(tmp_path), run_id="r")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "eval.csv").write_bytes(b"time,env_step\n\xff\xfe,\x00\n")
    learner = Learner(cfg, Actor(cfg, 0).spec)
    hub = InProcessTransport()
    weights = encode(learner.weights_message())
    hub.serve_latest(keys.latest_weights_key(cfg.run_id), lambda: weights)
    loop = EvaluatorLoop(cfg, ("cam_a",), InProcessTransport(hub.bus))
    assert loop.ev.past_steps == [] and loop.ev.policy_version == 1
    loop.close()
    hub.close()


def _one_episode():
    from actors.evaluator import Episodes

    return Episodes(returns=[-1.0], final_success=[False], any_success=[False], video=None)


def test_a_learner_resumed_without_its_replay_lets_actors_refill_it(tmp_path) -> None:
    """Counters restored, replay empty: the rate limiter alone would pause the actors (the
    learner is behind) while the learner cannot update (no batch): a deadlock."""
    cfg = smoke(runs_dir=str(tmp_path), learner={"init_steps": 100, "max_ahead": 50})
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    learner.counters.env_steps, learner.counters.updates = 160, 19  # from a checkpoint
    assert learner.limiter.allowed_env_steps(19) < 160 + cfg.actor.chunk_steps
    actor.on_weights(learner.weights_message())
    for _ in range(200):
        actor.on_progress(learner.progress_message({}))
        if actor.paused():
            break
        chunk = actor.step()
        if chunk is not None:
            learner.ingest(chunk)
        while learner.may_update():
            learner.maybe_update()
    assert len(learner.replay) >= cfg.agent.batch_size and learner.counters.updates > 19
    actor.close()


def test_every_logged_row_has_the_actor_step_values(tmp_path) -> None:
    """The actor and α step every other update; with an even log_every the logged update never
    holds one: the row takes them from the previous update (progress.csv had NaN in every row)."""
    cfg = smoke(runs_dir=str(tmp_path), total_steps=300)
    assert cfg.learner.log_every % cfg.agent.actor_update_every == 0
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    rows = []
    while learner.counters.env_steps < cfg.total_steps:
        chunk = actor.step()
        if chunk is not None:
            learner.ingest(chunk)
        while learner.may_update():
            stats = learner.maybe_update()
            if stats:
                rows.append(learner.progress_row(learner.progress_message({})))
    assert len(rows) >= 10
    for row in rows:
        for col in ("actor_loss", "entropy", "alpha", "critic_loss", "recon_loss"):
            assert np.isfinite(row[col]), (col, row)


def test_an_actor_counts_its_steps_the_progress_has_not_seen(tmp_path) -> None:
    """A progress that left the learner before our last chunk arrived does not count that chunk
    (nor the chunk being filled): the actor adds them to the run's steps, so that one actor
    stops at the budget exactly (it used to forget them and overshoot by a chunk)."""
    cfg = smoke(runs_dir=str(tmp_path), total_steps=40, learner={"init_steps": 10})
    actor = Actor(cfg, 0)
    learner = Learner(cfg, actor.spec)
    chunks: list[TransitionChunk] = []
    while len(chunks) < 2:
        c = actor.step()
        if c is not None:
            chunks.append(c)
    for _ in range(3):  # three steps into the third chunk
        assert actor.step() is None
    learner.ingest(chunks[0])
    stale = learner.progress_message({})  # the learner has chunk 1 only
    actor.on_progress(stale)
    assert stale.env_steps == chunks[0].steps
    assert actor.run_env_steps() == chunks[0].steps + chunks[1].steps + 3 == actor.env_steps
    learner.ingest(chunks[1])
    actor.on_progress(learner.progress_message({}))
    assert actor.run_env_steps() == actor.env_steps  # the unsent 3 steps, once
    while not actor.paused():
        c = actor.step()
        if c is not None:
            learner.ingest(c)
            actor.on_progress(learner.progress_message({}))
    assert actor.env_steps == 40  # not one chunk more
    actor.close()


def test_two_actors_toward_the_budget_end_it_exactly(tmp_path) -> None:
    """Each actor sees only its own unsent steps: at the budget's last steps both may send a
    chunk. The learner ingests up to the budget (the chunk that crosses it cut, the next one
    left out), counts both chunks as received and says what it left out."""
    cfg = smoke(runs_dir=str(tmp_path), total_steps=25)
    actors = [Actor(cfg, 0), Actor(cfg, 1)]
    learner = Learner(cfg, actors[0].spec)

    def chunk(a: Actor) -> TransitionChunk:
        while (c := a.step()) is None:
            pass
        return decode(encode(c), expect=TransitionChunk)

    first = [chunk(actors[0]), chunk(actors[1])]  # 10 steps each, each opening an episode
    assert [c.steps for c in first] == [10, 10] and first[0].first_step == 0
    for c in first:
        assert learner.ingest(c) is not None
    crossing, past = chunk(actors[0]), chunk(actors[1])
    stored = learner.ingest(crossing)
    assert stored is not None and stored.steps == 5  # 20 + 5 = the budget
    assert np.array_equal(stored.actions, crossing.actions[:5])
    assert all(f.shape[0] == 5 for f in stored.frames.values())  # not an episode's first chunk
    assert learner.ingest(past) is None
    counts = learner.counters
    assert counts.env_steps == 25 == len(learner.replay) and counts.past_budget_steps == 5 + 10
    assert learner.done and counts.seq_gaps == 0 and counts.duplicate_chunks == 0
    received = learner.progress_message({}).received
    assert received == {"actor0": crossing.position, "actor1": past.position}
    # an episode's first chunk keeps its reset frame: K = T + 1
    head = first[0].head(3)
    assert head.steps == 3 and all(f.shape[0] == 4 for f in head.frames.values())
    with pytest.raises(ValueError, match="head"):
        first[0].head(0)
    for a in actors:
        a.close()


def test_progress_rates_cover_the_interval_since_the_previous_message(
    tmp_path, monkeypatch
) -> None:
    import learner.core as core

    clock = iter([100.0, 102.0, 106.0])
    monkeypatch.setattr(core.time, "monotonic", lambda: next(clock))
    cfg = smoke(runs_dir=str(tmp_path))
    learner = Learner(cfg, Actor(cfg, 0).spec)
    learner.counters.env_steps, learner.counters.updates = 5_000, 1_000  # as resumed
    first = learner.progress_message({})
    # nothing to measure yet: not 5,000 steps "in" the time since the learner started
    assert (first.ingest_steps_per_s, first.updates_per_s) == (0.0, 0.0)
    learner.counters.env_steps, learner.counters.updates = 5_100, 1_010
    second = learner.progress_message({})
    assert (second.ingest_steps_per_s, second.updates_per_s) == (50.0, 5.0)
    learner.counters.env_steps += 40
    third = learner.progress_message({})  # the last interval only, not since the first
    assert (third.ingest_steps_per_s, third.updates_per_s) == (10.0, 0.0)
