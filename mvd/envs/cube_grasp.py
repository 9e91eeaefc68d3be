"""Panda Cube Grasping: Hsu et al. 2022's task ("panda-cube-grasp") and our shaped variant.

The design in full: docs/design/mvd.envs.cube_grasp.md.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from mvd.envs.panda import PandaSim, Task

FINGER_LINKS = (9, 10)
"""The Panda's finger links (panda-gym's and Hsu's URDF number them alike)."""
FINGERS_OPEN = 0.08
"""Finger gap at the start of an episode (fully open, both tasks)."""

# -- Hsu et al.'s task ("panda-cube-grasp"), from moojink/cube-grasping ---------------------------
CUBE_SIZE = 0.05
CUBE_MASS = 1.0
CUBE_FRICTION = 1.0
CUBE_RANGE = 0.1
"""The cube's centre starts uniformly in [-CUBE_RANGE, CUBE_RANGE]^2 (table coordinates)."""
EE_START_LOW = np.array([-0.3, -0.1, 0.125])
EE_START_HIGH = np.array([-0.1, 0.1, 0.225])
LIFT_GOAL = 0.25
"""Lift of the cube's centre that succeeds (their 0.05 -> 0.3 m)."""
HOLD_MIN_GAP = 0.015
"""Holding needs the closing fingers to have stalled at a gap above this (their 0.015)."""
HOLD_REWARD = 10.0
LIFT_REWARD = 100.0
"""Per unit of lift / LIFT_GOAL gained while holding."""
SUCCESS_REWARD = 1000.0
STEP_PENALTY = 0.5

# -- the shaped variant ("panda-cube-grasp-shaped"), our constants --------------------------------
SHAPED_CUBE_SIZE = 0.04
SHAPED_CUBE_MASS = 1.0
EE_LOW = np.array([-0.1, -0.1, 0.1])
EE_HIGH = np.array([0.1, 0.1, 0.25])
"""The shaped variant's end-effector start box."""
LIFT_HEIGHT = 0.05
GRASP_BONUS = 0.25
LIFT_BONUS = 1.0


class CubeTask(Task):
    """A panda-gym `Task` with a cube on the table; subclasses set the layout and the reward.

    The goal is the cube's rest position raised by the lift that succeeds. `closing` is set by
    `CubeGraspSim` before each physics step: whether that step's action closes the gripper.
    """

    cube_size: ClassVar[float]
    cube_mass: ClassVar[float]
    cube_friction: ClassVar[float | None]
    """None: pybullet's default."""
    ee_low: ClassVar[NDArray[np.float64]]
    ee_high: ClassVar[NDArray[np.float64]]
    """The end-effector starts uniformly in this box."""
    lift_goal: ClassVar[float]

    def __init__(self, sim: Any, get_ee_position: Any, get_fingers_width: Any) -> None:
        super().__init__(sim)
        self.get_ee_position = get_ee_position
        self.get_fingers_width = get_fingers_width
        self.closing = False
        with self.sim.no_rendering():
            self.sim.create_plane(z_offset=-0.4)
            self.sim.create_table(length=1.1, width=0.7, height=0.4, x_offset=-0.3)
            self.sim.create_box(
                body_name="cube",
                half_extents=np.ones(3) * self.cube_size / 2,
                mass=self.cube_mass,
                position=np.array([0.0, 0.0, self.cube_size / 2]),
                rgba_color=np.array([0.1, 0.9, 0.1, 1.0]),
                lateral_friction=self.cube_friction,
            )

    def reset(self) -> None:
        xy = self.np_random.uniform(-CUBE_RANGE, CUBE_RANGE, 2)
        start = np.array([xy[0], xy[1], self.cube_size / 2])
        self.sim.set_base_pose("cube", start, np.array([0.0, 0.0, 0.0, 1.0]))
        self.goal = start + np.array([0.0, 0.0, self.lift_goal])
        self.closing = False

    def get_obs(self) -> NDArray[np.float64]:
        return np.asarray(self.sim.get_base_position("cube"))

    def get_achieved_goal(self) -> NDArray[np.float64]:
        return np.asarray(self.sim.get_base_position("cube"))

    def fingers_touch(self) -> bool:
        """Both fingers touch the cube."""
        pc, ids = self.sim.physics_client, self.sim._bodies_idx
        return all(
            len(pc.getContactPoints(bodyA=ids["panda"], bodyB=ids["cube"], linkIndexA=link)) > 0
            for link in FINGER_LINKS
        )

    @abstractmethod
    def grasped(self) -> bool:
        """The task's notion of the cube being held."""

    @abstractmethod
    def outcome(self) -> tuple[float, bool]:
        """(reward, success) of the step just simulated; called once per env step."""


class HsuCubeGrasp(CubeTask):
    """Hsu et al.'s Cube Grasping (module docstring): holding, lift, reward and success."""

    cube_size = CUBE_SIZE
    cube_mass = CUBE_MASS
    cube_friction = CUBE_FRICTION
    ee_low = EE_START_LOW
    ee_high = EE_START_HIGH
    lift_goal = LIFT_GOAL

    def __init__(self, sim: Any, get_ee_position: Any, get_fingers_width: Any) -> None:
        super().__init__(sim, get_ee_position, get_fingers_width)
        self.lift_ref = 0.0
        """Lift at the last holding step (their ``_old_target_z_scaled``)."""

    def reset(self) -> None:
        super().reset()
        self.lift_ref = 0.0

    def grasped(self) -> bool:
        """Holding: the fingers stalled on the cube while closing (`Panda.get_is_holding`)."""
        return (
            self.closing and float(self.get_fingers_width()) > HOLD_MIN_GAP and self.fingers_touch()
        )

    def lift(self, cube: NDArray[np.float64]) -> float:
        """Lift of the cube's centre as a fraction of LIFT_GOAL (their ``target_z_scaled``)."""
        return float((cube[2] - self.cube_size / 2) / LIFT_GOAL)

    def reward(self, cube: NDArray[np.float64], holding: bool) -> float:
        """Hsu's reward of the state with the cube at `cube`, against the current lift_ref."""
        lift = self.lift(cube)
        d = float(np.linalg.norm(self.get_ee_position() - cube))
        r = -d + HOLD_REWARD * holding - STEP_PENALTY
        if holding:
            r += LIFT_REWARD * (lift - self.lift_ref)
        if holding and lift >= 1.0:
            r += SUCCESS_REWARD
        return r

    def outcome(self) -> tuple[float, bool]:
        cube = self.get_achieved_goal()
        holding = self.grasped()
        reward = self.reward(cube, holding)
        if holding:
            self.lift_ref = self.lift(cube)  # the reference moves on holding steps only
        return reward, holding and self.lift(cube) >= 1.0

    # panda-gym's goal-based signatures (its reset calls is_success); pure: lift_ref stays.
    def is_success(self, achieved_goal: NDArray[np.float64], desired_goal: Any = None) -> bool:
        return self.grasped() and self.lift(achieved_goal) >= 1.0

    def compute_reward(
        self, achieved_goal: NDArray[np.float64], desired_goal: Any, info: Any = None
    ) -> float:
        return self.reward(achieved_goal, self.grasped())


class ShapedCubeGrasp(CubeTask):
    """The shaped variant (module docstring): grasp and lift bonuses over -distance."""

    cube_size = SHAPED_CUBE_SIZE
    cube_mass = SHAPED_CUBE_MASS
    cube_friction = None
    ee_low = EE_LOW
    ee_high = EE_HIGH
    lift_goal = LIFT_HEIGHT

    def grasped(self) -> bool:
        """Both fingers touch the cube."""
        return self.fingers_touch()

    def grasped_and_lifted(self, cube: NDArray[np.float64]) -> tuple[bool, bool]:
        grasped = self.grasped()
        return grasped, grasped and bool(cube[2] - self.cube_size / 2 >= LIFT_HEIGHT)

    def outcome(self) -> tuple[float, bool]:
        cube = self.get_achieved_goal()
        grasped, lifted = self.grasped_and_lifted(cube)
        d = float(np.linalg.norm(self.get_ee_position() - cube))
        return -d + GRASP_BONUS * grasped + LIFT_BONUS * lifted, lifted

    def is_success(self, achieved_goal: NDArray[np.float64], desired_goal: Any = None) -> bool:
        return self.grasped_and_lifted(achieved_goal)[1]

    def compute_reward(
        self, achieved_goal: NDArray[np.float64], desired_goal: Any, info: Any = None
    ) -> float:
        grasped, lifted = self.grasped_and_lifted(achieved_goal)
        d = float(np.linalg.norm(self.get_ee_position() - achieved_goal))
        return -d + GRASP_BONUS * grasped + LIFT_BONUS * lifted


CUBE_TASKS: dict[str, type[CubeTask]] = {
    "panda-cube-grasp": HsuCubeGrasp,
    "panda-cube-grasp-shaped": ShapedCubeGrasp,
}


class CubeGraspSim(PandaSim):
    """Panda Cube Grasping (either variant, by task name) with the three MVD cameras."""

    block_gripper = False

    def __init__(self, *, task: str, **kwargs: Any) -> None:
        self._task_cls = CUBE_TASKS[task]
        super().__init__(task=task, **kwargs)

    def _make_task(self) -> CubeTask:
        return self._task_cls(
            self.sim,
            get_ee_position=self.robot.get_ee_position,
            get_fingers_width=self.robot.get_fingers_width,
        )

    def reset(self, seed: int) -> None:
        super().reset(seed)  # neutral arm, cube placed by the task's freshly seeded generator
        target = self.task.np_random.uniform(self.task.ee_low, self.task.ee_high)
        # Teleport the arm: inverse kinematics from the neutral pose, refined from each result.
        for _ in range(3):
            q = self.robot.inverse_kinematics(
                link=self.robot.ee_link, position=target, orientation=np.array([1.0, 0, 0, 0])
            )
            self.robot.set_joint_angles(np.concatenate([q[:7], [FINGERS_OPEN / 2] * 2]))

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self.task.closing = bool(action[3] < 0)  # Hsu's holding check reads it
        self.robot.set_action(action)
        self.sim.step()
        return self.task.outcome()

    def grasped(self) -> bool:
        """The task's holding check on the current state (for the last action's gripper sign)."""
        return bool(self.task.grasped())

    def cube_position(self) -> NDArray[np.float64]:
        return np.asarray(self.task.get_achieved_goal(), np.float64)
