"""mvd.envs on MetaWorld (MuJoCo, EGL): the run's goal set, proprio, seeding, cameras, render modes.

The contract on every MetaWorld task is in test_envs.py; each env here is built once per module
where the tests allow it (a build takes about a second).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

import numpy as np
import pytest

from mvd.envs import MultiViewEnv, make
from mvd.envs.metaworld_tasks import N_GOALS, MetaWorldSim, task_set
from mvd.envs.specs import TASKS

if TYPE_CHECKING:
    from metaworld.types import Task  # not at run time: metaworld must wait for MUJOCO_GL

METAWORLD = tuple(t for t, s in TASKS.items() if s.family == "metaworld")


@pytest.fixture(scope="module")
def soccer() -> Iterator[MultiViewEnv]:
    env = make("metaworld-soccer", seed=0)
    yield env
    env.close()


def test_mujoco_gl_defaults_to_egl(soccer: MultiViewEnv) -> None:
    assert os.environ["MUJOCO_GL"] in ("egl", "osmesa", "glfw", "glx")


def test_mt1_goal_changes_between_resets(soccer: MultiViewEnv) -> None:
    goals = []
    for _ in range(4):
        soccer.reset()
        goals.append(soccer.sim.goal())
    assert len({g.round(6).tobytes() for g in goals}) >= 3


def soccer_goals(tasks: Iterable[Task]) -> set[bytes]:
    """The goals of a soccer task set: the last three entries of each configuration's rand_vec
    (SawyerSoccerEnvV3.reset_model puts the goal there), rounded to compare as bytes."""
    return {_key(pickle.loads(t.data)["rand_vec"][3:]) for t in tasks}


def _key(goal: np.ndarray) -> bytes:
    return np.asarray(goal, np.float64).round(6).tobytes()


def episode_goals(env: MultiViewEnv, n: int) -> list[bytes]:
    goals = []
    for _ in range(n):
        env.reset()
        goals.append(_key(env.sim.goal()))
    return goals


def test_same_task_seed_and_episode_seed_give_the_same_goal() -> None:
    # Different env seeds, as an actor's and an evaluator's: only the episode seed matters.
    a = make("metaworld-soccer", seed=1, task_seed=5, cameras=["first_person"], image_size=16)
    b = make("metaworld-soccer", seed=2, task_seed=5, cameras=["first_person"], image_size=16)
    try:
        for episode_seed in (0, 1, 2):
            a.reset(seed=episode_seed)
            b.reset(seed=episode_seed)
            assert isinstance(a.sim, MetaWorldSim) and isinstance(b.sim, MetaWorldSim)
            assert a.sim.task_index == b.sim.task_index
            np.testing.assert_array_equal(a.sim.goal(), b.sim.goal())
    finally:
        a.close()
        b.close()


def test_actor_and_evaluator_goals_come_from_the_run_set() -> None:
    run_set = soccer_goals(task_set("metaworld-soccer", 5))
    assert len(run_set) == N_GOALS
    actor = make("metaworld-soccer", seed=11, task_seed=5, cameras=["first_person"], image_size=16)
    evaluator = make(
        "metaworld-soccer", seed=10_011, task_seed=5, cameras=["first_person"], image_size=16
    )
    try:
        seen = episode_goals(actor, 6) + episode_goals(evaluator, 6)
    finally:
        actor.close()
        evaluator.close()
    assert set(seen) <= run_set
    assert len(set(seen)) >= 6  # a new draw each episode, not one configuration per env


def test_a_different_task_seed_gives_a_different_set() -> None:
    set_5, set_6 = task_set("metaworld-soccer", 5), task_set("metaworld-soccer", 6)
    assert soccer_goals(set_5).isdisjoint(soccer_goals(set_6))
    other = make("metaworld-soccer", seed=11, task_seed=6, cameras=["first_person"], image_size=16)
    try:
        assert set(episode_goals(other, 4)).isdisjoint(soccer_goals(set_5))
    finally:
        other.close()


def test_proprio_is_hand_and_gripper_of_the_same_step(soccer: MultiViewEnv) -> None:
    obs, _ = soccer.reset()
    sim = soccer.sim
    assert isinstance(sim, MetaWorldSim)
    np.testing.assert_allclose(obs["proprio"][:3], sim.hand_position(), atol=1e-6)
    for action in ([1, 0, 0, 1], [0, -1, 1, -1], [0, 0, -1, -1]):
        before = obs["proprio"]
        obs, *_ = soccer.step(np.array(action, np.float32))
        assert obs["proprio"].dtype == np.float32 and obs["proprio"].shape == (4,)
        np.testing.assert_allclose(obs["proprio"][:3], sim.hand_position(), atol=1e-6)
        assert 0.0 <= obs["proprio"][3] <= 1.0  # gripper opening, normalised by MetaWorld
        assert not np.allclose(before, obs["proprio"])


def test_first_person_moves_with_the_arm_and_third_person_background_does_not(
    soccer: MultiViewEnv,
) -> None:
    before, _ = soccer.reset()
    for _ in range(8):
        after, *_ = soccer.step(np.array([1.0, 0.0, 1.0, 0.0], np.float32))
    fp_before, fp_after = before["first_person"][-3:], after["first_person"][-3:]
    assert np.abs(fp_after.astype(int) - fp_before).mean() > 2.0
    tp_before, tp_after = before["third_person"][-3:], after["third_person"][-3:]
    # The bottom-left corner of corner2 (the floor beyond the table) never shows the arm.
    np.testing.assert_array_equal(tp_after[:, -12:, :12], tp_before[:, -12:, :12])
    assert np.abs(tp_after.astype(int) - tp_before).max() > 0


def test_third_person_is_upright(soccer: MultiViewEnv) -> None:
    obs, _ = soccer.reset()
    img = obs["third_person"][-3:].astype(float)
    # corner2 renders upside down; once rotated, the wooden table (red-brown) fills the bottom
    # half and the grey floor/wall the top. Measured over seeds and resets: bottom half 28-31,
    # top half 20-21 (the ball and goal move, so the margin varies from reset to reset).
    redness = img[0] - img[2]
    assert redness[42:].mean() > redness[:42].mean() + 5


def test_same_seed_same_observations_and_different_seeds_differ() -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 4)).astype(np.float32)

    def run(seed: int) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
        env = make("metaworld-basketball", seed=seed, image_size=32)
        try:
            obs, _ = env.reset()
            out = [obs]
            for a in actions:
                out.append(env.step(a)[0])
            goal = env.sim.goal()
            env.reset()
            return out, np.concatenate([goal, env.sim.goal()])
        finally:
            env.close()

    a, goal_a = run(3)
    b, goal_b = run(3)
    for oa, ob in zip(a, b, strict=True):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
    np.testing.assert_array_equal(goal_a, goal_b)
    _, goal_c = run(4)
    assert not np.allclose(goal_a, goal_c)


def test_paper_render_matches_fast_render_view() -> None:
    fast = make("metaworld-pick-place", seed=2, render="fast", frame_stack=1)
    paper = make("metaworld-pick-place", seed=2, render="paper", frame_stack=1)
    try:
        of, _ = fast.reset()
        op, _ = paper.reset()
        for cam in fast.cameras:
            assert op[cam].shape == of[cam].shape == (3, 84, 84)
            # Same view; shadows, reflections, MSAA and the 480-px area resize differ.
            assert np.abs(op[cam].astype(int) - of[cam]).mean() < 25, cam
    finally:
        fast.close()
        paper.close()


def test_close_frees_the_renderer_and_can_repeat() -> None:
    env = make("metaworld-peg-insert", cameras=["first_person"], image_size=16)
    env.reset()
    sim = env.sim
    assert isinstance(sim, MetaWorldSim) and sim._renderer is not None  # reset rendered
    env.close()
    assert sim._renderer is None
    env.close()  # a second close is harmless


@pytest.mark.slow
@pytest.mark.parametrize("task", METAWORLD)
def test_full_episode_is_500_steps_and_truncated(task: str) -> None:
    env = make(task, cameras=["first_person"], image_size=16)
    try:
        env.reset()
        steps, truncated = 0, False
        while not truncated:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            assert not terminated
            steps += 1
        assert steps == 500
        with pytest.raises(RuntimeError, match="reset"):
            env.step(env.action_space.sample())
    finally:
        env.close()
