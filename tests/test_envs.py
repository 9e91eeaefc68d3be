"""mvd.envs: the env contract on every task, the Panda tasks with scripted controllers, frame
stacking and action repeat (on a fake simulator and on the smoke task), seeding, errors.

MetaWorld-specific checks are in test_envs_metaworld.py.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from numpy.typing import NDArray

import mvd.envs as envs
from mvd.config import PRESETS, apply_overrides, preset
from mvd.envs import MultiViewEnv, make, make_from_config, obs_spec, obs_spec_of
from mvd.envs.panda import PandaSim
from mvd.envs.specs import TASKS, task_spec

PANDA = ("panda-reach", "panda-cube-grasp", "panda-cube-grasp-shaped")
METAWORLD = tuple(t for t, s in TASKS.items() if s.family == "metaworld")
# A region of each task's third-person image that only ever shows background, and the camera.
BACKGROUND = {
    "panda-reach": ("third_person_front", np.s_[:, 0:10, 0:10]),
    "panda-cube-grasp": ("third_person_front", np.s_[:, 0:10, 0:10]),
    "panda-cube-grasp-shaped": ("third_person_front", np.s_[:, 0:10, 0:10]),
    **{t: ("third_person", np.s_[:, -12:, 0:12]) for t in METAWORLD},
}


def rollout(env: gym.Env, actions: NDArray[np.float32], seed: int | None = None) -> list:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return out


def assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for oa, ob in zip(a, b, strict=True):
        assert oa.keys() == ob.keys()
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)


# -- the contract, on every task ---------------------------------------------------------------


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_builds_resets_and_steps(task: str) -> None:
    spec = task_spec(task)
    # a paper task as its preset configures it, in the fast render (the smoke preset's 16 px
    # frames: tests/test_policy_server.py)
    paper = task in PRESETS and task != "smoke"
    cfg = apply_overrides(preset(task), {"env.render": "fast"}).env if paper else None
    env = make_from_config(cfg, seed=1, task_seed=0) if cfg else make(task, seed=1)
    try:
        assert env.cameras == spec.cameras
        box = env.action_space
        assert isinstance(box, gym.spaces.Box) and box.shape == (spec.action_dim,)
        assert np.all(box.low == -1) and np.all(box.high == 1)
        obs, info = env.reset()
        assert env.observation_space.contains(obs)
        assert info == {"is_success": False, "any_success": False}
        fs = env.frame_stack
        for cam in spec.cameras:
            assert obs[cam].shape == (3 * fs, 84, 84) and obs[cam].dtype == np.uint8
        assert ("proprio" in obs) == (spec.family == "metaworld")
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert isinstance(reward, float) and np.isfinite(reward)
            assert terminated is False and truncated is False
            assert isinstance(info["is_success"], bool) and isinstance(info["any_success"], bool)
        # Different cameras see different images.
        latest = [obs[cam][-3:].astype(int) for cam in spec.cameras]
        for i in range(len(latest)):
            for j in range(i + 1, len(latest)):
                assert np.abs(latest[i] - latest[j]).mean() > 5, (spec.cameras[i], spec.cameras[j])
        s = obs_spec(env)
        assert s.cameras == spec.cameras and s.action_dim == spec.action_dim
        assert s.image_shape == (3 * fs, 84, 84)
        assert s.proprio_dim == (spec.proprio_dim if env.use_proprio else 0)
        if cfg is not None:  # the learner and the policy server size their nets from the config
            assert obs_spec_of(cfg) == s
    finally:
        env.close()


@pytest.mark.parametrize("task", PANDA)
def test_first_person_moves_with_the_arm_and_third_person_background_does_not(task: str) -> None:
    cam, region = BACKGROUND[task]
    env = make(task, cameras=["first_person", cam], seed=0)
    try:
        before, _ = env.reset()
        action = np.zeros(env.task.action_dim, np.float32)
        action[:3] = (0.0, 1.0, 1.0)  # sideways and up
        for _ in range(4):
            after, *_ = env.step(action)
        moved = np.abs(after["first_person"].astype(int) - before["first_person"]).mean()
        assert moved > 2.0
        np.testing.assert_array_equal(after[cam][region], before[cam][region])
        assert np.abs(after[cam].astype(int) - before[cam]).max() > 0  # the arm is in view
    finally:
        env.close()


def test_camera_subset_and_order_are_kept() -> None:
    env = make("panda-reach", cameras=["third_person_side", "first_person"], image_size=32)
    try:
        obs, _ = env.reset()
        assert env.cameras == ("third_person_side", "first_person")
        assert set(obs) == {"third_person_side", "first_person"}
        assert obs["first_person"].shape == (3, 32, 32)
        assert obs_spec(env).cameras == ("third_person_side", "first_person")
    finally:
        env.close()


# -- errors --------------------------------------------------------------------------------------


def test_unknown_task_raises_listing_known_tasks() -> None:
    with pytest.raises(ValueError, match=r"known tasks: panda-reach, panda-cube-grasp, .*smoke"):
        make("panda-push")


def test_unknown_camera_raises_listing_known_cameras() -> None:
    with pytest.raises(ValueError, match="known cameras: cam_a, cam_b"):
        make("smoke", cameras=["cam_a", "wrist"])
    with pytest.raises(ValueError, match="known cameras: first_person, third_person_front"):
        make("panda-reach", cameras=["third_person"])


def test_bad_settings_raise() -> None:
    with pytest.raises(ValueError, match="render"):
        make("smoke", render="pretty")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="proprio"):
        make("panda-reach", proprio=True)
    with pytest.raises(ValueError, match="frame_stack"):
        make("smoke", frame_stack=0)


def test_import_loads_no_simulator_and_registers_gym_ids() -> None:
    code = (
        "import sys, mvd.envs, gymnasium\n"
        "heavy = {'pybullet', 'mujoco', 'metaworld', 'panda_gym', 'torch', 'zenoh'}\n"
        "assert not heavy & set(sys.modules), heavy & set(sys.modules)\n"
        "assert {s.gym_id for s in mvd.envs.TASKS.values()} <= set(gymnasium.registry)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_gym_make_with_registered_id() -> None:
    env = gym.make("mvd/Smoke-v0", image_size=16, seed=3)
    try:
        obs, _ = env.reset()
        assert obs["cam_a"].shape == (3, 16, 16)
        assert obs_spec(env).cameras == ("cam_a", "cam_b")
    finally:
        env.close()


def test_make_from_config_and_defaults() -> None:
    from mvd.config import EnvConfig, preset

    env = envs.make_from_config(
        EnvConfig(task="smoke", image_size=16, proprio=True), seed=0, task_seed=0
    )
    assert obs_spec(env).proprio_dim == 2 and env.frame_stack == 1
    env = envs.make_from_config(preset("smoke").env, seed=0, task_seed=0)
    assert obs_spec(env).image_shape == (3, 16, 16) and not env.use_proprio
    # Defaults of make(): 1 frame and no proprio on Panda/smoke, action repeat 1.
    env = make("smoke")
    assert (env.frame_stack, env.action_repeat, env.use_proprio) == (1, 1, False)


# -- seeding ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["smoke", *PANDA])
def test_same_seed_same_observations(task: str) -> None:
    shape = (5, task_spec(task).action_dim)
    actions = np.random.default_rng(0).uniform(-1, 1, shape).astype(np.float32)
    a, b = make(task, seed=7, image_size=32), make(task, seed=7, image_size=32)
    try:
        assert_same(rollout(a, actions), rollout(b, actions))
        # The second episode too, and reset(seed=...) replays an episode exactly.
        assert_same(rollout(a, actions), rollout(b, actions))
        assert_same(rollout(a, actions, seed=11), rollout(b, actions, seed=11))
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("task", ["smoke", *PANDA])
def test_different_seeds_give_different_goals(task: str) -> None:
    goals = []
    for seed in range(3):
        env = make(task, seed=seed, cameras=task_spec(task).cameras[:1], image_size=16)
        try:
            env.reset()
            first = env.sim.goal()
            env.reset()
            goals.append(np.concatenate([first, env.sim.goal()]))
        finally:
            env.close()
    assert len({g.tobytes() for g in goals}) == 3


# -- Panda tasks -----------------------------------------------------------------------------------


def reach_controller(env: MultiViewEnv) -> NDArray[np.float32]:
    # panda-gym moves the end-effector by 0.05 * action per step.
    assert isinstance(env.sim, PandaSim)
    delta = env.sim.goal() - env.sim.ee_position()
    return np.clip(delta / 0.05, -1, 1).astype(np.float32)


def test_reach_scripted_controller_succeeds_and_random_policy_does_not() -> None:
    env = make("panda-reach", cameras=["first_person"], image_size=16, seed=0)
    try:
        for _ in range(3):
            env.reset()
            rewards = []
            for t in range(task_spec("panda-reach").episode_steps):
                _, reward, terminated, truncated, info = env.step(reach_controller(env))
                rewards.append(reward)
                assert not terminated  # the paper's protocol: no early end on success
                assert truncated == (t == 49)
            assert info["is_success"] and info["any_success"]
            assert rewards[-1] > -0.05 and rewards[-1] > rewards[0]
        final = []
        for _ in range(5):
            env.reset()
            done = False
            while not done:
                _, _, _, done, info = env.step(env.action_space.sample())
            final.append(info["is_success"])
        assert sum(final) <= 1
    finally:
        env.close()


def test_cube_grasp_scripted_policy_grasps_lifts_and_succeeds() -> None:
    from mvd.envs.cube_grasp import GRASP_BONUS, LIFT_BONUS, CubeGraspSim

    env = make("panda-cube-grasp-shaped", cameras=["first_person"], image_size=16, seed=0)
    sim = env.sim
    assert isinstance(sim, CubeGraspSim)
    try:
        for _ in range(2):
            env.reset()
            start_ee, cube0 = sim.ee_position(), sim.cube_position()
            assert start_ee[2] > 0.09  # the arm starts above the cube
            phase, closing, rewards, grasped = "above", 0, [], []
            for _ in range(50):
                ee, cube = sim.ee_position(), sim.cube_position()
                if phase == "above":
                    target, grip = cube + np.array([0, 0, 0.08]), 1.0
                    phase = "down" if np.linalg.norm(target - ee) < 0.01 else phase
                elif phase == "down":
                    target, grip = cube, 1.0
                    phase = "close" if np.linalg.norm(target - ee) < 0.008 else phase
                elif phase == "close":
                    target, grip, closing = cube, -1.0, closing + 1
                    phase = "lift" if closing >= 4 else phase
                else:
                    target, grip = np.array([cube[0], cube[1], 0.2]), -1.0
                action = np.append(np.clip((target - ee) / 0.05, -1, 1), grip)
                _, reward, _, _, info = env.step(action.astype(np.float32))
                rewards.append(reward)
                grasped.append(sim.grasped())
            rewards_np = np.array(rewards)
            assert any(grasped)
            # Grasp bonus on (cube held, not yet lifted), then the lift bonus too.
            assert np.any((rewards_np > GRASP_BONUS - 0.05) & (rewards_np < GRASP_BONUS + 0.01))
            assert rewards_np[-1] > GRASP_BONUS + LIFT_BONUS - 0.05
            assert info["is_success"] and info["any_success"]
            assert sim.cube_position()[2] > cube0[2] + 0.1
    finally:
        env.close()


def test_cube_grasp_random_policy_does_not_lift() -> None:
    env = make("panda-cube-grasp-shaped", cameras=["first_person"], image_size=16, seed=1)
    try:
        env.reset()
        done = False
        while not done:
            _, reward, _, done, info = env.step(env.action_space.sample())
            assert reward < 1.0
        assert not info["any_success"]
    finally:
        env.close()


def test_fast_and_paper_panda_render_the_same_scene() -> None:
    fast = make("panda-reach", render="fast", seed=4)
    paper = make("panda-reach", render="paper", seed=4)
    try:
        of, _ = fast.reset()
        op, _ = paper.reset()
        np.testing.assert_allclose(fast.sim.goal(), paper.sim.goal())
        for cam in fast.cameras:
            diff = np.abs(of[cam].astype(int) - op[cam])
            # Same view and scene; only the arm's meshes and the shadows differ.
            assert diff.mean() < 15, cam
            assert (diff > 0).mean() > 0.005, cam
    finally:
        fast.close()
        paper.close()


# -- frame stacking, action repeat, episode bookkeeping (fake simulator) ------------------------


class CountingSim:
    """A fake `Simulator`: its image is the step count, success only at the listed steps."""

    def __init__(self, success_at: tuple[int, ...] = ()) -> None:
        self.t = 0
        self.success_at = success_at
        self.actions: list[NDArray[np.float32]] = []

    def reset(self, seed: int) -> None:
        self.t = 0

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self.t += 1
        self.actions.append(action.copy())
        return float(self.t), self.t in self.success_at

    def render(self, camera: str) -> NDArray[np.uint8]:
        return np.full((4, 4, 3), self.t, np.uint8)

    def proprio(self) -> NDArray[np.float32]:
        return np.array([self.t, 0], np.float32)

    def goal(self) -> NDArray[np.float64]:
        return np.zeros(2)

    def close(self) -> None:
        pass


def fake_env(frame_stack: int = 1, action_repeat: int = 1, success_at: tuple[int, ...] = ()):
    sim = CountingSim(success_at)
    env = MultiViewEnv(
        sim,
        task_spec("smoke"),
        cameras=("cam_a",),
        image_size=4,
        frame_stack=frame_stack,
        action_repeat=action_repeat,
        use_proprio=True,
        seed=0,
    )
    return env, sim


def frames(obs: dict) -> list[int]:
    """The step count drawn in each stacked frame, oldest first."""
    return [int(obs["cam_a"][3 * k, 0, 0]) for k in range(obs["cam_a"].shape[0] // 3)]


def test_frame_stack_starts_with_copies_and_keeps_oldest_first() -> None:
    env, _ = fake_env(frame_stack=3)
    obs, _ = env.reset()
    assert frames(obs) == [0, 0, 0]
    seen = [frames(env.step(np.zeros(2, np.float32))[0]) for _ in range(4)]
    assert seen == [[0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]
    # Observations are copies: the env does not write into arrays it handed out.
    obs, *_ = env.step(np.zeros(2, np.float32))
    kept = obs["cam_a"].copy()
    env.step(np.zeros(2, np.float32))
    np.testing.assert_array_equal(obs["cam_a"], kept)
    assert frames(env.reset()[0]) == [0, 0, 0]


def test_action_repeat_applies_the_action_k_times_and_sums_rewards() -> None:
    env, sim = fake_env(frame_stack=2, action_repeat=3)
    env.reset()
    action = np.array([0.5, -2.0], np.float32)
    obs, reward, _, truncated, _ = env.step(action)
    assert sim.t == 3 and reward == 1 + 2 + 3
    assert all(np.array_equal(a, [0.5, -1.0]) for a in sim.actions)  # clipped to [-1, 1]
    assert frames(obs) == [0, 3] and obs["proprio"][0] == 3  # image and proprio of step 3
    # 20 env steps per episode: 6 full decisions, then a last one of 2 steps.
    decisions = 1
    while not truncated:
        _, reward, _, truncated, _ = env.step(action)
        decisions += 1
    assert decisions == 7 and sim.t == 20 and reward == 19 + 20
    with pytest.raises(RuntimeError, match="reset"):
        env.step(action)


def test_success_is_checked_at_every_inner_step() -> None:
    env, _ = fake_env(action_repeat=2, success_at=(3, 6))
    env.reset()
    a = np.zeros(2, np.float32)
    infos = [env.step(a)[-1] for _ in range(4)]  # env steps 2, 4, 6, 8
    assert [i["is_success"] for i in infos] == [False, False, True, False]
    assert [i["any_success"] for i in infos] == [False, True, True, True]
    assert env.reset()[1]["any_success"] is False


def test_step_before_reset_raises() -> None:
    env, _ = fake_env()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


def test_smoke_action_repeat_matches_repeated_steps() -> None:
    k1, k2 = (
        make("smoke", seed=5, image_size=16),
        make("smoke", seed=5, image_size=16, action_repeat=2),
    )
    o1, _ = k1.reset()
    o2, _ = k2.reset()
    np.testing.assert_array_equal(o1["cam_a"], o2["cam_a"])
    a = np.array([0.3, -0.4], np.float32)
    _, ra, *_ = k1.step(a)
    o1, rb, *_ = k1.step(a)
    o2, r2, *_ = k2.step(a)
    assert r2 == pytest.approx(ra + rb)
    np.testing.assert_array_equal(o1["cam_b"], o2["cam_b"])


# -- the smoke task --------------------------------------------------------------------------------


def test_smoke_is_solved_by_moving_to_the_goal() -> None:
    env = make("smoke", image_size=16, seed=2, proprio=True)
    for _ in range(3):
        obs, _ = env.reset()
        for _ in range(20):
            delta = env.sim.goal() - obs["proprio"]
            obs, reward, _, truncated, info = env.step(
                np.clip(delta / 0.25, -1, 1).astype(np.float32)
            )
        assert truncated and info["is_success"] and reward > -0.15
    # The two cameras draw the same scene differently, with dots visible at 16 px.
    a, b = obs["cam_a"], obs["cam_b"]
    assert not np.array_equal(a, b)
    for img in (a, b):
        colours = {tuple(c) for c in img.reshape(3, -1).T}
        assert len(colours) >= 3  # background, agent, goal


# -- pictures -------------------------------------------------------------------------------------


def test_camera_grid_and_png(tmp_path: Path) -> None:
    from mvd.envs.show import camera_grid, save_camera_grid

    grid = camera_grid("smoke", steps=2, image_size=16)
    assert grid.shape == (16, 32, 3) and grid.dtype == np.uint8
    out = save_camera_grid(["smoke", "smoke"], tmp_path / "g.png", steps=1, image_size=16)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="known tasks"):
        save_camera_grid(["nope"], tmp_path / "x.png")
