"""Panda Cube Grasping: Hsu et al. 2022's task ("panda-cube-grasp") and our shaped variant.

Both run on panda-gym's robot and controller with the gripper enabled (4-D action: end-effector
displacement of 0.05 m per unit, finger-gap change of 0.2 m per unit, 20 x 2 ms of physics per
step) on panda-gym's table, whose top is z = 0; the robot base is at (-0.6, 0, 0), facing +x.

"panda-cube-grasp" is the task of Hsu et al., "Vision-based manipulators need to also see from
their hands" (ICLR 2022), as released in github.com/moojink/cube-grasping (commit 9f8cccd):
- Reward per step (``PandaEnv.step`` in ``cube_grasping/env/panda_env.py``)::

      -d + 10 * holding + [holding] * 100 * (lift - lift_ref) + 1000 * success - 0.5

  d = distance from the end-effector (``panda_grasptarget``) to the cube's centre;
  lift = (cube centre z - start z) / 0.25, their ``target_z_scaled`` (0 at rest, 1 at the goal
  height); lift_ref is that value at the last step that was *holding*, 0 at the start of an
  episode, and only moves on holding steps (``_old_target_z_scaled``). So the lift term is 100
  per 0.25 m (400 per metre, not 100), and dropping and re-grasping the cube does not pay twice.
- holding (``Panda.get_is_holding`` in ``cube_grasping/env/panda.py``): both finger links touch
  the cube, the step's action closed the gripper (gripper action < 0) and the finger gap is
  still above 0.015 m: the gripper stalled on the cube while closing. A touch with an open or
  still gripper is not holding.
- success (``PandaEnv.get_info``): holding with lift >= 1, i.e. the cube's centre raised from
  0.05 to 0.3 m in their frame (table top at 0.025 there): 0.25 m here, centre at >= 0.275.
- Episodes end on success (``terminated = info['success']``) and are otherwise truncated at 40
  steps (``max_episode_steps=40`` in ``cube_grasping/env/__init__.py``).
- The cube (``cube_grasping/asset/cube.urdf`` loaded with ``globalScaling=0.05``): 5 cm, 1 kg,
  lateral friction 1.0 (pybullet ignores the URDF's inertia without URDF_USE_INERTIA_FROM_FILE,
  so the box inertia panda-gym computes is the one their cube had). It starts at rest, uniform
  in x in [-0.1, 0.1], y in [-0.4, -0.2] of their frame (``sample_target_init_pos``); the
  end-effector starts uniform in x in [-0.1, 0.1], y in [-0.2, 0], z in [0.15, 0.25]
  (``sample_panda_init_pos``) with the fingers fully open (``Panda.reset``: 0.04 each).
- Their frame to ours: their robot base is at (0, 0.3, 0) facing -y, so forward = 0.3 - y and
  sideways = x; heights are taken relative to the table top. Cube: x, y in [-0.1, 0.1] here;
  end-effector: x in [-0.3, -0.1], y in [-0.1, 0.1], z in [0.125, 0.225]. Their base sits 2.5 cm
  below their table top, ours level with it: relative to the robot, the scene is 2.5 cm lower.

Not taken from their code: their own PyBullet Panda (IK-driven, 0.1 m and 0.05 m gap per unit
action, 24 x 1/240 s per step), their table, camera and textured brown cube. We keep
panda-gym's robot and controller (as Panda Reach), the MVD cameras and a green cube.

"panda-cube-grasp-shaped" is the variant this project used before (constants ours, neither the
paper nor any released code gives them): a 4 cm cube with the default friction, the
end-effector box EE_LOW..EE_HIGH, 50 steps without termination and the reward
``-d + GRASP_BONUS * grasped + LIFT_BONUS * lifted``, where grasped = both fingers touch the cube
and lifted = grasped with its bottom LIFT_HEIGHT above the table; success = lifted.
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
