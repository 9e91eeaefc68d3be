"""Panda tasks on panda-gym 3.0.7 (PyBullet DIRECT, TinyRenderer) and their three cameras.

The design in full: docs/design/mvd.envs.panda.md.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvd.envs.panda_lowpoly import lowpoly_urdf


@contextmanager
def c_output_silenced(fds: tuple[int, ...] = (1,)) -> Iterator[None]:
    """Send C-level output on `fds` to /dev/null: pybullet prints its build time (stderr) on
    import and panda-gym's background-colour options (stdout) on every connect, into every
    actor's log otherwise. Python exceptions still propagate."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved: list[int] = []
    try:
        saved.extend(os.dup(fd) for fd in fds)
    except OSError:  # a closed descriptor: leave the output alone
        for old in saved:
            os.close(old)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        for fd, old in zip(fds, saved, strict=True):
            os.dup2(old, fd)
            os.close(old)
        os.close(devnull)


with c_output_silenced((1, 2)):
    import pybullet as p
    from panda_gym.envs.core import RobotTaskEnv, Task
    from panda_gym.envs.robots.panda import Panda
    from panda_gym.envs.tasks.reach import Reach
    from panda_gym.pybullet import PyBullet

FOV, NEAR, FAR = 60.0, 0.01, 1000.0
STATIC_CAMERAS: dict[str, dict[str, Any]] = {
    "third_person_front": {"target": (-0.2, 0.0, 0.0), "distance": 1.0, "yaw": 90, "pitch": -20},
    "third_person_side": {"target": (0.1, -0.3, 0.23), "distance": 0.41, "yaw": 35, "pitch": -32},
}
BASE_POSITION = np.array([-0.6, 0.0, 0.0])
"""Where panda-gym puts the robot base (the table top is z = 0)."""


class _Panda(Panda):
    """panda-gym's Panda robot, loading its visuals from `urdf` (None: the stock URDF)."""

    def __init__(self, sim: Any, urdf: str | None, **kwargs: Any) -> None:
        self._urdf = urdf
        super().__init__(sim, **kwargs)

    def _load_robot(self, file_name: str, base_position: NDArray[np.float64]) -> None:
        super()._load_robot(self._urdf or file_name, base_position)


class PandaSim:
    """A panda-gym robot + task with the three MVD cameras: the base of the Panda simulators.

    Subclasses give the task (`_make_task`) and the gripper setting; `env` is the panda-gym
    ``RobotTaskEnv`` underneath, `robot` and `task` its parts. `shadow` switches TinyRenderer's
    shadows (on in "paper" mode, off in "fast" mode; benchmarks flip it).
    """

    block_gripper = True

    def __init__(
        self, *, task: str, image_size: int, render: str, seed: int, task_seed: int = 0
    ) -> None:
        del task, seed, task_seed  # all randomness comes per episode in reset()
        self.image_size = image_size
        self.render_mode = render
        with c_output_silenced():
            self.sim = PyBullet(render_mode="rgb_array", renderer="Tiny")
        self.pc = self.sim.physics_client
        urdf = lowpoly_urdf() if render == "fast" else None
        self.robot = _Panda(
            self.sim,
            urdf,
            block_gripper=self.block_gripper,
            base_position=BASE_POSITION,
            control_type="ee",
        )
        self.task = self._make_task()
        self.env = RobotTaskEnv(self.robot, self.task)
        self._body = self.sim._bodies_idx["panda"]
        self.shadow = render == "paper"
        self._proj = self.pc.computeProjectionMatrixFOV(FOV, 1.0, NEAR, FAR)
        self._static_views = {
            name: self.pc.computeViewMatrixFromYawPitchRoll(
                cameraTargetPosition=c["target"],
                distance=c["distance"],
                yaw=c["yaw"],
                pitch=c["pitch"],
                roll=0,
                upAxisIndex=2,
            )
            for name, c in STATIC_CAMERAS.items()
        }

    def _make_task(self) -> Any:
        raise NotImplementedError

    def reset(self, seed: int) -> None:
        self.env.reset(seed=seed)

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        # panda-gym terminates on success; the paper's protocol does not, so that flag is dropped.
        _, reward, _, _, info = self.env.step(action)
        return float(reward), bool(info["is_success"])

    def render(self, camera: str) -> NDArray[np.uint8]:
        view = self._first_person_view() if camera == "first_person" else self._static_views[camera]
        s = self.image_size
        rgba = self.pc.getCameraImage(
            s,
            s,
            view,
            self._proj,
            shadow=int(self.shadow),
            flags=p.ER_NO_SEGMENTATION_MASK,
            renderer=p.ER_TINY_RENDERER,
        )[2]
        return np.asarray(rgba, np.uint8).reshape(s, s, 4)[:, :, :3]

    def _first_person_view(self) -> Any:
        state = self.pc.getLinkState(self._body, self.robot.ee_link, computeForwardKinematics=True)
        pos = np.asarray(state[0])
        rot = np.asarray(self.pc.getMatrixFromQuaternion(state[1])).reshape(3, 3)
        x, z = rot[:, 0], rot[:, 2]
        return self.pc.computeViewMatrix(pos - 0.08 * z - 0.15 * x, pos + 0.1 * z, x)

    def proprio(self) -> NDArray[np.float32]:
        return np.zeros(0, np.float32)  # the paper uses no proprio on Panda

    def goal(self) -> NDArray[np.float64]:
        return np.asarray(self.task.get_goal(), np.float64)

    def ee_position(self) -> NDArray[np.float64]:
        """Position of the grasp target between the fingers (panda-gym's end-effector)."""
        return np.asarray(self.robot.get_ee_position(), np.float64)

    def close(self) -> None:
        self.env.close()


class ReachSim(PandaSim):
    """Panda Reach (``PandaReachDense-v3``): move the end-effector to the green sphere."""

    def _make_task(self) -> Task:
        return Reach(self.sim, reward_type="dense", get_ee_position=self.robot.get_ee_position)
