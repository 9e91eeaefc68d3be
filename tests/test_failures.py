"""Camera failures during an episode: the schedule grammar, per-step availability, the feed of
frames, and the evaluator playing an episode to its end while a camera is gone."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from actors.evaluator import Evaluator
from learner.core import Learner
from mvd.config import ConfigError, decisions_per_episode, preset
from mvd.failures import (
    GRAMMAR,
    NO_FAILURES,
    CameraFeed,
    FixedFailures,
    Outage,
    RandomFailures,
    check_schedule_cameras,
    parse_schedule,
)

CAMS = ("first_person", "third_person_front", "third_person_side")

VALID = [
    "",
    "  ",
    "first_person@25",
    "first_person@25-40,cam_b@10",
    " first_person @ 25 - 40 , cam_b@10 ",
    "first_person+third_person_side@3",
    "a@0",
    "random:p=0.02,seed=3",
    "random:p=0.5",
    "random:p=0.1,r=0.3,seed=0",
    "random: p=1, r=0",
]
SYNTAX_ERRORS = [
    ("first_person", "first_person"),
    ("first_person@", "first_person@"),
    ("first_person@x", "first_person@x"),
    ("first_person@3-", "first_person@3-"),
    ("a@1,,b@2", "''"),
    ("a@1,", "''"),
    ("a@-3", "a@-3"),
    ("9cam@3", "9cam@3"),
    ("a+@3", "a+@3"),
    ("random:", "''"),
    ("random:q=0.1", "q=0.1"),
    ("random:p", "'p'"),
    ("a@1;b@2", "a@1;b@2"),
]
SEMANTIC_ERRORS = [
    ("a@40-25", "a@40-25"),
    ("a@5-5", "a@5-5"),
    ("a+a@5", "a+a@5"),
    ("random:seed=3", "seed=3"),
    ("random:p=1.5", "p=1.5"),
    ("random:p=nan", "p=nan"),
    ("random:p=abc", "p=abc"),
    ("random:p=0.1,p=0.2", "p=0.2"),
    ("random:p=0.1,seed=-1", "seed=-1"),
]


# ---- parsing ---------------------------------------------------------------------------------


def test_parse_fixed_events_with_recovery_and_several_cameras() -> None:
    s = parse_schedule("first_person@25-40, cam_b@10,a+b@3")
    assert s == FixedFailures(
        (Outage(("first_person",), 25, 40), Outage(("cam_b",), 10), Outage(("a", "b"), 3))
    )
    assert s.text == "first_person@25-40,cam_b@10,a+b@3"
    assert parse_schedule(s.text) == s  # the canonical text parses back to the same schedule


def test_parse_random_defaults_recovery_to_p() -> None:
    assert parse_schedule("random:p=0.02,seed=3") == RandomFailures(p=0.02, r=0.02, seed=3)
    assert parse_schedule("random:p=0.1,r=0.5") == RandomFailures(p=0.1, r=0.5, seed=0)
    s = parse_schedule("random:p=0.02,seed=3")
    assert parse_schedule(s.text) == s


def test_empty_schedule_is_no_failures() -> None:
    assert parse_schedule("") is NO_FAILURES and parse_schedule(" ").text == ""


@pytest.mark.parametrize(("text", "part"), SYNTAX_ERRORS + SEMANTIC_ERRORS)
def test_parse_errors_name_the_bad_part_and_the_grammar(text: str, part: str) -> None:
    with pytest.raises(ValueError) as e:
        parse_schedule(text)
    msg = str(e.value)
    assert f"bad part {part}" in msg or f"bad part {part!r}" in msg, msg
    assert GRAMMAR in msg


def test_config_validates_schedules_with_the_parser() -> None:
    for text in VALID:
        parse_schedule(text)
    for task, text in (
        ("panda-reach", "first_person@25-40,third_person_side@10"),
        ("smoke", "random:p=0.02,seed=3"),
        ("smoke", "cam_a+cam_b@3"),
    ):
        assert preset(task, evaluator={"fail_schedule": text}).evaluator.fail_schedule == text
    for text, _ in (*SYNTAX_ERRORS, *SEMANTIC_ERRORS):
        with pytest.raises(ConfigError, match=r"evaluator\.fail_schedule"):
            preset("panda-reach", evaluator={"fail_schedule": text})
    with pytest.raises(ConfigError, match="unknown camera"):  # names are the run's cameras
        preset("smoke", evaluator={"fail_schedule": "first_person@3"})


def test_unknown_cameras_are_rejected_against_the_training_cameras() -> None:
    check_schedule_cameras(parse_schedule("first_person@3"), CAMS)
    check_schedule_cameras(parse_schedule("random:p=0.5"), CAMS)
    with pytest.raises(ValueError, match=r"unknown camera\(s\) \['cam_z'\]"):
        check_schedule_cameras(parse_schedule("first_person@3,cam_z@4"), CAMS)


# ---- timelines -------------------------------------------------------------------------------


def test_fixed_timeline_fails_and_recovers_at_the_named_steps() -> None:
    tl = parse_schedule("first_person@2-4,third_person_side@3").timeline(CAMS, 6)
    a, f, s = CAMS
    assert tl == [(a, f, s), (a, f, s), (f, s), (f,), (a, f), (a, f)]


def test_fixed_timeline_never_removes_the_last_camera() -> None:
    a, f, s = CAMS
    tl = parse_schedule("first_person+third_person_side@1,third_person_front@2-3").timeline(CAMS, 4)
    # at step 2 every camera is scheduled out: the one delivering at step 1 stays
    assert tl == [(a, f, s), (f,), (f,), (f,)]
    # cameras outside the evaluated set are ignored there
    assert parse_schedule("first_person@1").timeline((f, s), 3) == [(f, s)] * 3
    assert parse_schedule("first_person@0").timeline((a,), 2) == [(a,), (a,)]


def test_random_timeline_is_reproducible_per_episode_and_never_empty() -> None:
    sched = parse_schedule("random:p=0.3,seed=3")
    one = sched.timeline(CAMS, 200, episode=7)
    assert one == sched.timeline(CAMS, 200, episode=7)
    assert one != sched.timeline(CAMS, 200, episode=8)
    assert one != parse_schedule("random:p=0.3,seed=4").timeline(CAMS, 200, episode=7)
    assert all(len(step) >= 1 for step in one)
    counts = [len(step) for step in one]
    assert min(counts) == 1 and max(counts) == 3  # failures and recoveries both happen
    # p = 1, r = 0: everything fails at once but the first camera; nothing ever comes back
    assert parse_schedule("random:p=1,r=0").timeline(CAMS, 3) == [(CAMS[0],)] * 3
    assert parse_schedule("random:p=0").timeline(CAMS, 5) == [CAMS] * 5


def test_random_failure_and_recovery_rates_match_p_and_r() -> None:
    p, r, steps = 0.05, 0.2, 20_000
    tl = parse_schedule(f"random:p={p},r={r},seed=1").timeline(("x", "y", "z"), steps)
    up = np.array([[c in step for step in tl] for c in ("x", "y", "z")])
    fails = (up[:, :-1] & ~up[:, 1:]).sum() / up[:, :-1].sum()
    recovers = (~up[:, :-1] & up[:, 1:]).sum() / (~up[:, :-1]).sum()
    assert fails == pytest.approx(p, rel=0.15) and recovers == pytest.approx(r, rel=0.15)


# ---- the feed of frames ----------------------------------------------------------------------


def frames_of(t: int, cams: tuple[str, ...], stack: int) -> dict[str, np.ndarray]:
    """An env-like stacked obs whose newest frame of camera k at step t is filled with 10k + t."""
    out: dict[str, Any] = {}
    for k, c in enumerate(cams):
        out[c] = np.concatenate(
            [np.full((3, 2, 2), 10 * k + max(0, t - i), np.uint8) for i in range(stack - 1, -1, -1)]
        )
    out["proprio"] = np.full(2, t, np.float32)
    return out


def test_feed_without_failures_equals_the_env_stacks() -> None:
    feed = CameraFeed(NO_FAILURES.timeline(CAMS, 6))
    for t in range(6):
        obs = frames_of(t, CAMS, 3)
        seen = feed.observe(t, obs)
        assert set(seen) == {*CAMS, "proprio"}
        for c in CAMS:
            np.testing.assert_array_equal(seen[c], obs[c])


def test_feed_drops_failed_cameras_and_restarts_a_recovered_stack() -> None:
    a, f, s = CAMS
    feed = CameraFeed(parse_schedule("first_person@2-4").timeline(CAMS, 6))
    seen = [feed.observe(t, frames_of(t, CAMS, 3)) for t in range(6)]
    assert [tuple(k for k in x if k != "proprio") for x in seen] == [
        (a, f, s),
        (a, f, s),
        (f, s),
        (f, s),
        (a, f, s),
        (a, f, s),
    ]
    # back at step 4: copies of its frame of step 4 (it never delivered frames 2 and 3)
    assert [int(seen[4][a][3 * i, 0, 0]) for i in range(3)] == [4, 4, 4]
    assert [int(seen[5][a][3 * i, 0, 0]) for i in range(3)] == [4, 4, 5]
    np.testing.assert_array_equal(seen[5][f], frames_of(5, CAMS, 3)[f])
    with pytest.raises(ValueError, match="observe steps"):
        feed.observe(9, frames_of(9, CAMS, 3))


# ---- the evaluator ---------------------------------------------------------------------------


class Spy:
    """Wraps `Policy.act`: records the cameras and observation keys of every call."""

    def __init__(self, act: Any) -> None:
        self.act = act
        self.calls: list[tuple[tuple[str, ...], tuple[str, ...]]] = []

    def __call__(self, obs: Any, proprio: Any = None, **kw: Any) -> np.ndarray:
        self.calls.append((tuple(kw["cameras"]), tuple(k for k in obs if k != "proprio")))
        return self.act(obs, proprio, **kw)


def smoke_evaluator(tmp_path: Any, schedule: str, cameras: tuple[str, ...]) -> Evaluator:
    cfg = preset("smoke", runs_dir=str(tmp_path), evaluator={"fail_schedule": schedule})
    ev = Evaluator(cfg, cameras)
    learner = Learner(cfg, ev.spec)
    ev.on_weights(learner.weights_message())
    ev.on_progress(learner.progress_message({}))
    return ev


def test_a_camera_failing_mid_episode_leaves_the_policy_the_others(tmp_path: Any) -> None:
    ev = smoke_evaluator(tmp_path, "cam_a@5", ("cam_a", "cam_b"))
    spy = Spy(ev.policy.act)
    ev.policy.act = spy  # type: ignore[method-assign]
    r = ev.evaluate(episodes=2)
    steps = decisions_per_episode(ev.cfg)
    assert len(spy.calls) == 2 * steps  # both episodes played to their end, none restarted
    for episode in (spy.calls[:steps], spy.calls[steps:]):
        cameras = [c for c, _ in episode]
        assert cameras == [("cam_a", "cam_b")] * 5 + [("cam_b",)] * (steps - 5)
        assert all(c == keys for c, keys in episode)  # the policy saw no other camera's pixels
    assert r.fail_schedule == "cam_a@5" and r.camera_set == "all" and r.episodes == 2
    ev.close()


def test_failure_and_recovery_and_subset_evaluators_ignore_other_cameras(tmp_path: Any) -> None:
    ev = smoke_evaluator(tmp_path, "cam_b@3-6", ("cam_a", "cam_b"))
    spy = Spy(ev.policy.act)
    ev.policy.act = spy  # type: ignore[method-assign]
    ev.evaluate(episodes=1)
    steps = decisions_per_episode(ev.cfg)
    both, a = ("cam_a", "cam_b"), ("cam_a",)
    assert [c for c, _ in spy.calls] == [both] * 3 + [a] * 3 + [both] * (steps - 6)
    ev.close()
    # the cam_a evaluator under the same schedule: cam_b is not there to fail
    ev = smoke_evaluator(tmp_path, "cam_b@3-6", ("cam_a",))
    spy = Spy(ev.policy.act)
    ev.policy.act = spy  # type: ignore[method-assign]
    ev.evaluate(episodes=1)
    assert [c for c, _ in spy.calls] == [a] * steps
    ev.close()


def test_evaluator_rejects_bad_schedules(tmp_path: Any) -> None:
    cfg = preset("smoke", runs_dir=str(tmp_path))
    with pytest.raises(ValueError, match="unknown camera"):
        Evaluator(cfg, ("cam_a",), fail_schedule="cam_z@3")
    with pytest.raises(ValueError, match="bad part"):
        Evaluator(cfg, ("cam_a",), fail_schedule="cam_a@9-3")


def test_run_evaluator_reports_the_schedule_in_the_result_and_eval_csv(tmp_path: Any) -> None:
    """The process shell over an in-process transport: a fake learner serves its weights and
    progress; one evaluation under a schedule is published and appended to eval.csv."""
    import csv
    import threading

    from actors.worker import run_evaluator
    from protocol import EvalResult, InProcessTransport, decode, encode, keys

    cfg = preset("smoke", runs_dir=str(tmp_path), run_id="fails")
    ev_probe = Evaluator(cfg, ("cam_a",))
    learner = Learner(cfg, ev_probe.spec)
    ev_probe.close()
    hub = InProcessTransport()
    weights = encode(learner.weights_message())
    hub.serve_latest(keys.latest_weights_key(cfg.run_id), lambda: weights)
    results_sub = hub.subscribe(keys.eval_all_key(cfg.run_id))
    stop = threading.Event()
    out: list[Any] = []
    worker = threading.Thread(
        target=lambda: out.extend(
            run_evaluator(
                cfg,
                ("cam_a", "cam_b"),
                InProcessTransport(hub.bus),
                stop,
                follow=False,
                fail_schedule="cam_b@2-4, cam_a@6",
            )
        )
    )
    worker.start()
    progress = encode(learner.progress_message({}))
    while worker.is_alive():  # until the evaluator has subscribed and run once
        hub.publish(keys.progress_key(cfg.run_id), progress)
        worker.join(0.05)
    assert len(out) == 1 and out[0].fail_schedule == "cam_b@2-4,cam_a@6"
    sample = results_sub.get(timeout=1.0)
    assert sample is not None and sample.key == keys.eval_key(cfg.run_id, "all")
    published = decode(sample.payload)
    assert isinstance(published, EvalResult) and published.fail_schedule == "cam_b@2-4,cam_a@6"
    with (tmp_path / "fails" / "eval.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["camera_set"], r["fail_schedule"]) for r in rows] == [("all", "cam_b@2-4,cam_a@6")]
    hub.close()
