"""Panda Cube Grasping on the real pybullet simulator: Hsu et al.'s reward, holding check,
success rule and episode end ("panda-cube-grasp"), and the shaped variant
("panda-cube-grasp-shaped"); plus the env's termination protocol on a fake simulator.

Hand-set states are teleports (inverse kinematics for the arm, a base pose for the cube, then a
collision pass so that contacts are current); the expected rewards are Hsu's formula by hand:
-d + 10 * holding + 100 * (lift - lift_ref) * holding + 1000 * success - 0.5, with
lift = (cube z - 0.025) / 0.25 and d read back from pybullet.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

from mvd.config import EnvConfig
from mvd.envs import MultiViewEnv, make
from mvd.envs.cube_grasp import CubeGraspSim
from mvd.envs.specs import task_spec

DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # the gripper pointing down (panda-gym's IK target)


@pytest.fixture(scope="module")
def hsu() -> Iterator[MultiViewEnv]:
    env = make("panda-cube-grasp", cameras=["first_person"], image_size=16, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def shaped() -> Iterator[MultiViewEnv]:
    env = make("panda-cube-grasp-shaped", cameras=["first_person"], image_size=16, seed=0)
    yield env
    env.close()


def cube_sim(env: MultiViewEnv) -> CubeGraspSim:
    assert isinstance(env.sim, CubeGraspSim)
    return env.sim


def place(
    sim: CubeGraspSim, cube: NDArray[np.float64], gap: float, ee: NDArray[np.float64]
) -> float:
    """Teleport the arm (grasp point at `ee`, finger gap `gap`) and the cube (centre `cube`);
    returns d = |end-effector - cube| as pybullet has it."""
    for _ in range(3):  # IK from the previous pose, refined from each result
        q = sim.robot.inverse_kinematics(link=sim.robot.ee_link, position=ee, orientation=DOWN)
        sim.robot.set_joint_angles(np.concatenate([q[:7], [gap / 2] * 2]))
    sim.sim.set_base_pose("cube", cube, np.array([0.0, 0.0, 0.0, 1.0]))
    sim.pc.performCollisionDetection()
    assert np.linalg.norm(sim.ee_position() - ee) < 3e-3  # the arm got where it was sent
    return float(np.linalg.norm(sim.ee_position() - sim.cube_position()))


def grasp_action(sim: CubeGraspSim, phase: list[str], t_closed: list[int]) -> NDArray[np.float32]:
    """A scripted grasp: above the cube, down, close for 3 steps, then lift to z = 0.35."""
    ee, cube = sim.ee_position(), sim.cube_position()
    if phase[0] == "above":
        target, grip = cube + np.array([0.0, 0.0, 0.06]), 1.0
        if np.linalg.norm(target - ee) < 0.015:
            phase[0] = "down"
    elif phase[0] == "down":
        target, grip = cube, 1.0
        if np.linalg.norm(target - ee) < 0.01:
            phase[0] = "close"
    elif phase[0] == "close":
        target, grip = cube, -1.0
        t_closed[0] += 1
        if t_closed[0] >= 3:
            phase[0] = "lift"
    else:
        target, grip = np.array([cube[0], cube[1], 0.35]), -1.0
    return np.append(np.clip((target - ee) / 0.05, -1, 1), grip).astype(np.float32)


# -- the specs -----------------------------------------------------------------------------------


def test_specs_hsu_ends_on_success_in_40_steps_and_shaped_runs_50() -> None:
    hsu, shaped = task_spec("panda-cube-grasp"), task_spec("panda-cube-grasp-shaped")
    assert (hsu.episode_steps, hsu.ends_on_success, hsu.action_dim) == (40, True, 4)
    assert (shaped.episode_steps, shaped.ends_on_success, shaped.action_dim) == (50, False, 4)
    assert not task_spec("panda-reach").ends_on_success
    assert EnvConfig(task="panda-cube-grasp-shaped").task == "panda-cube-grasp-shaped"


def test_hsu_reset_places_a_5cm_cube_and_the_arm_in_their_ranges(hsu: MultiViewEnv) -> None:
    sim = cube_sim(hsu)
    cubes, ees = [], []
    for k in range(20):
        hsu.reset(seed=k)
        cubes.append(sim.cube_position())
        ees.append(sim.ee_position())
        assert sim.robot.get_fingers_width() == pytest.approx(0.08)
    cube_N3, ee_N3 = np.array(cubes), np.array(ees)
    # At rest on the table: the centre half of 5 cm up.
    assert np.all(np.abs(cube_N3[:, :2]) <= 0.1) and np.allclose(cube_N3[:, 2], 0.025)
    assert np.ptp(cube_N3[:, :2], axis=0).min() > 0.1  # spread over the square
    low, high = np.array([-0.3, -0.1, 0.125]), np.array([-0.1, 0.1, 0.225])
    assert np.all(ee_N3 >= low - 3e-3) and np.all(ee_N3 <= high + 3e-3)


# -- Hsu's holding check and reward on hand-set states ---------------------------------------------


def test_holding_needs_both_fingers_a_closing_action_and_a_stalled_gap(hsu: MultiViewEnv) -> None:
    sim = cube_sim(hsu)
    hsu.reset(seed=0)
    ee = np.array([0.0, 0.0, 0.125])
    cases = [  # (finger gap, cube offset from the grasp point, closing, holding)
        (0.048, (0.0, 0.0, 0.0), True, True),  # the 5 cm cube squeezed while closing
        (0.048, (0.0, 0.0, 0.0), False, False),  # the same contact, gripper not closing
        (0.08, (0.0, 0.0, 0.0), True, False),  # open fingers around it: no contact
        (0.048, (0.0, 0.03, 0.0), True, False),  # only one finger touches it
        (0.010, (0.0, 0.0, 0.0), True, False),  # both touch but the gap is not above 0.015
    ]
    for gap, offset, closing, holding in cases:
        place(sim, ee + np.array(offset), gap, ee)
        sim.task.closing = closing
        assert sim.grasped() is holding, (gap, offset, closing)


def test_reward_of_hand_set_states_is_hsus_formula(hsu: MultiViewEnv) -> None:
    sim = cube_sim(hsu)
    hsu.reset(seed=0)
    task = sim.task

    # Cube at rest on the table, arm up and away, gripper open: -d - 0.5.
    d = place(sim, np.array([0.05, 0.02, 0.025]), 0.08, np.array([-0.2, 0.0, 0.2]))
    assert d == pytest.approx(np.linalg.norm([0.25, 0.02, 0.175]), abs=3e-3)
    task.closing = False
    assert task.outcome() == (pytest.approx(-d - 0.5), False)

    # Held with the centre 10 cm up (lift 0.1 / 0.25 = 0.4, reference 0): -d + 10 + 40 - 0.5.
    cube = np.array([0.0, 0.0, 0.125])
    d = place(sim, cube, 0.048, cube)
    task.closing = True
    assert task.outcome() == (pytest.approx(-d + 10 + 40 - 0.5), False)
    # The same state again: the reference moved to 0.4, no lift gained.
    assert task.outcome() == (pytest.approx(-d + 10 - 0.5), False)
    # Let go (not closing) and raise it: no holding, no lift term, the reference stays at 0.4.
    cube = np.array([0.0, 0.0, 0.2])
    d = place(sim, cube, 0.048, cube)
    task.closing = False
    assert task.outcome() == (pytest.approx(-d - 0.5), False)
    # Held at 0.275 (lift 1.0): 100 * (1.0 - 0.4) for the lift and 1000 for success.
    cube = np.array([0.0, 0.0, 0.275])
    d = place(sim, cube, 0.048, cube)
    task.closing = True
    assert task.outcome() == (pytest.approx(-d + 10 + 60 + 1000 - 0.5), True)
    # Higher still but not held: no success.
    cube = np.array([0.0, 0.0, 0.3])
    d = place(sim, cube, 0.048, cube)
    task.closing = False
    assert task.outcome() == (pytest.approx(-d - 0.5), False)


# -- episodes --------------------------------------------------------------------------------------


def test_an_episode_that_succeeds_is_terminated_at_that_step(hsu: MultiViewEnv) -> None:
    sim = cube_sim(hsu)
    for seed in (0, 1):
        hsu.reset(seed=seed)
        phase, t_closed, held, t = ["above"], [0], False, 0
        terminated = truncated = False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = hsu.step(grasp_action(sim, phase, t_closed))
            t += 1
            held |= sim.grasped()
            if not terminated:
                assert reward < 100 and not info["is_success"]
        assert terminated and not truncated and t < 40, t
        assert held and info["is_success"] and info["any_success"]
        assert reward > 1000  # the success bonus on the terminating step
        assert sim.cube_position()[2] >= 0.275
        with pytest.raises(RuntimeError, match="reset"):
            hsu.step(np.zeros(4, np.float32))


def test_without_success_the_episode_is_truncated_at_40_steps(hsu: MultiViewEnv) -> None:
    sim = cube_sim(hsu)
    hsu.reset(seed=2)
    for t in range(1, 41):
        _, reward, terminated, truncated, info = hsu.step(np.zeros(4, np.float32))
        d = float(np.linalg.norm(sim.ee_position() - sim.cube_position()))
        assert reward == pytest.approx(-d - 0.5)  # nothing held: distance and time penalty
        assert not terminated and truncated == (t == 40)
        assert not info["is_success"]
    with pytest.raises(RuntimeError, match="after 40 env steps"):
        hsu.step(np.zeros(4, np.float32))


# -- the shaped variant ----------------------------------------------------------------------------


def test_shaped_variant_keeps_the_old_reward_and_50_steps(shaped: MultiViewEnv) -> None:
    sim = cube_sim(shaped)
    shaped.reset(seed=0)
    assert sim.cube_position()[2] == pytest.approx(0.02)  # a 4 cm cube at rest
    task = sim.task
    # Both fingers on the cube is grasped, closing or not; lifted = bottom 5 cm up.
    cube = np.array([0.0, 0.0, 0.02 + 0.06])
    d = place(sim, cube, 0.038, cube)
    task.closing = False
    assert task.outcome() == (pytest.approx(-d + 0.25 + 1.0), True)
    cube = np.array([0.0, 0.0, 0.02 + 0.03])
    d = place(sim, cube, 0.038, cube)
    assert task.outcome() == (pytest.approx(-d + 0.25), False)
    d = place(sim, cube, 0.08, cube)
    assert task.outcome() == (pytest.approx(-d), False)

    # A scripted grasp succeeds and the episode still runs all 50 steps.
    shaped.reset(seed=0)
    phase, t_closed, successes = ["above"], [0], []
    for t in range(1, 51):
        _, _, terminated, truncated, info = shaped.step(grasp_action(sim, phase, t_closed))
        successes.append(info["is_success"])
        assert not terminated and truncated == (t == 50)
    assert any(successes) and info["is_success"]


# -- the env's termination protocol (fake simulator) -----------------------------------------------


class SucceedAtSim:
    """A fake `Simulator`: reward = step count, success from step `at` on."""

    def __init__(self, at: int) -> None:
        self.at, self.t = at, 0

    def reset(self, seed: int) -> None:
        self.t = 0

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self.t += 1
        return float(self.t), self.t >= self.at

    def render(self, camera: str) -> NDArray[np.uint8]:
        return np.full((4, 4, 3), self.t, np.uint8)

    def proprio(self) -> NDArray[np.float32]:
        return np.zeros(0, np.float32)

    def goal(self) -> NDArray[np.float64]:
        return np.zeros(2)

    def close(self) -> None:
        pass


def fake_env(at: int, action_repeat: int, ends_on_success: bool = True) -> MultiViewEnv:
    spec = dataclasses.replace(task_spec("smoke"), ends_on_success=ends_on_success)  # 20 steps
    return MultiViewEnv(
        SucceedAtSim(at),
        spec,
        cameras=("cam_a",),
        image_size=4,
        frame_stack=1,
        action_repeat=action_repeat,
        use_proprio=False,
        seed=0,
    )


def test_action_repeat_stops_at_the_terminating_step() -> None:
    env = fake_env(at=5, action_repeat=3)
    env.reset()
    a = np.zeros(2, np.float32)
    assert env.step(a)[1:4] == (1 + 2 + 3, False, False)
    obs, reward, terminated, truncated, info = env.step(a)  # steps 4, 5: success at 5
    assert (reward, terminated, truncated) == (4 + 5, True, False)
    assert info == {"is_success": True, "any_success": True}
    assert obs["cam_a"][0, 0, 0] == 5  # the frame of the terminating step
    with pytest.raises(RuntimeError, match="after 5 env steps"):
        env.step(a)
    env.reset()  # a reset starts a new episode
    assert env.step(a)[2:4] == (False, False)


def test_success_on_the_last_step_is_terminated_and_truncated() -> None:
    env = fake_env(at=20, action_repeat=1)
    env.reset()
    for _ in range(19):
        assert env.step(np.zeros(2, np.float32))[2:4] == (False, False)
    assert env.step(np.zeros(2, np.float32))[2:4] == (True, True)


def test_a_task_that_does_not_end_on_success_runs_on() -> None:
    env = fake_env(at=2, action_repeat=1, ends_on_success=False)
    env.reset()
    ends = [env.step(np.zeros(2, np.float32))[2:4] for _ in range(20)]
    assert ends == [(False, False)] * 19 + [(False, True)]
