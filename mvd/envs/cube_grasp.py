"""Panda Cube Grasping (Hsu et al. 2022), on panda-gym's task API with the gripper enabled.

The cube (4 cm, 1 kg, green) starts anywhere in a 0.2 m square on the table; the end-effector
starts at a random point of a box above it with the gripper open. The action is 4-D
(end-effector displacement, gripper opening change). Reward per step:

    -||grasp target - cube centre|| + GRASP_BONUS * grasped + LIFT_BONUS * lifted

where *grasped* means both fingers touch the cube and *lifted* means grasped with the cube's
bottom at least LIFT_HEIGHT above the table. Success = lifted. 50 steps, no termination. Neither
the paper nor the official code gives the constants; these are ours, sized so that the bonuses
dominate the distance term (at most ~0.5 m) once the cube is held.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvd.envs.panda import PandaSim, Task

CUBE_SIZE = 0.04
CUBE_MASS = 1.0
CUBE_RANGE = 0.1
"""The cube's centre starts uniformly in [-CUBE_RANGE, CUBE_RANGE]^2 (table coordinates)."""
EE_LOW = np.array([-0.1, -0.1, 0.1])
EE_HIGH = np.array([0.1, 0.1, 0.25])
"""The end-effector starts uniformly in this box."""
LIFT_HEIGHT = 0.05
GRASP_BONUS = 0.25
LIFT_BONUS = 1.0
FINGERS_OPEN = 0.08
"""Finger gap at the start of an episode (fully open)."""
FINGER_LINKS = (9, 10)


class CubeGrasp(Task):
    """The panda-gym `Task`: goal = the cube's rest position raised by LIFT_HEIGHT."""

    def __init__(self, sim: Any, get_ee_position: Any) -> None:
        super().__init__(sim)
        self.get_ee_position = get_ee_position
        with self.sim.no_rendering():
            self.sim.create_plane(z_offset=-0.4)
            self.sim.create_table(length=1.1, width=0.7, height=0.4, x_offset=-0.3)
            self.sim.create_box(
                body_name="cube",
                half_extents=np.ones(3) * CUBE_SIZE / 2,
                mass=CUBE_MASS,
                position=np.array([0.0, 0.0, CUBE_SIZE / 2]),
                rgba_color=np.array([0.1, 0.9, 0.1, 1.0]),
            )

    def reset(self) -> None:
        xy = self.np_random.uniform(-CUBE_RANGE, CUBE_RANGE, 2)
        start = np.array([xy[0], xy[1], CUBE_SIZE / 2])
        self.sim.set_base_pose("cube", start, np.array([0.0, 0.0, 0.0, 1.0]))
        self.goal = start + np.array([0.0, 0.0, LIFT_HEIGHT])

    def get_obs(self) -> NDArray[np.float64]:
        return np.asarray(self.sim.get_base_position("cube"))

    def get_achieved_goal(self) -> NDArray[np.float64]:
        return np.asarray(self.sim.get_base_position("cube"))

    def grasped(self) -> bool:
        """Both fingers touch the cube."""
        pc, ids = self.sim.physics_client, self.sim._bodies_idx
        return all(
            len(pc.getContactPoints(bodyA=ids["panda"], bodyB=ids["cube"], linkIndexA=link)) > 0
            for link in FINGER_LINKS
        )

    def grasped_and_lifted(self, cube: NDArray[np.float64]) -> tuple[bool, bool]:
        grasped = self.grasped()
        return grasped, grasped and bool(cube[2] - CUBE_SIZE / 2 >= LIFT_HEIGHT)

    # The goal-based signatures are panda-gym's; the cube position is the achieved goal.
    def is_success(self, achieved_goal: NDArray[np.float64], desired_goal: Any = None) -> bool:
        return self.grasped_and_lifted(achieved_goal)[1]

    def compute_reward(
        self, achieved_goal: NDArray[np.float64], desired_goal: Any, info: Any = None
    ) -> float:
        grasped, lifted = self.grasped_and_lifted(achieved_goal)
        d = float(np.linalg.norm(self.get_ee_position() - achieved_goal))
        return -d + GRASP_BONUS * grasped + LIFT_BONUS * lifted


class CubeGraspSim(PandaSim):
    """Panda Cube Grasping with the three MVD cameras."""

    block_gripper = False

    def _make_task(self) -> CubeGrasp:
        return CubeGrasp(self.sim, get_ee_position=self.robot.get_ee_position)

    def reset(self, seed: int) -> None:
        super().reset(seed)  # neutral arm, cube placed by the task's freshly seeded generator
        target = self.task.np_random.uniform(EE_LOW, EE_HIGH)
        # Teleport the arm: inverse kinematics from the neutral pose, refined from each result.
        for _ in range(3):
            q = self.robot.inverse_kinematics(
                link=self.robot.ee_link, position=target, orientation=np.array([1.0, 0, 0, 0])
            )
            self.robot.set_joint_angles(np.concatenate([q[:7], [FINGERS_OPEN / 2] * 2]))

    def grasped(self) -> bool:
        return bool(self.task.grasped())

    def cube_position(self) -> NDArray[np.float64]:
        return np.asarray(self.task.get_achieved_goal(), np.float64)
