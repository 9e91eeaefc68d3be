"""MetaWorld 3.x tasks (MuJoCo) with the paper's two cameras, patched on the loaded model.

The design in full: docs/design/mvd.envs.metaworld_tasks.md.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from metaworld.types import Task

log = logging.getLogger(__name__)

ENV_NAMES = {
    "metaworld-soccer": "soccer-v3",
    "metaworld-basketball": "basketball-v3",
    "metaworld-pick-place": "pick-place-v3",
    "metaworld-peg-insert": "peg-insert-side-v3",
}
FIRST_PERSON_POS = (0.045, -0.06, 0.0)
FIRST_PERSON_FOVY = 100.0
THIRD_PERSON_FOVY = 25.0
PAPER_RENDER_SIZE = 480
_STOCK_CAMERAS = {"first_person": "gripperPOV", "third_person": "corner2"}


@functools.cache
def gl_backend() -> str:
    """Choose the MuJoCo GL backend (once per process) and log it."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen is None:
        if "mujoco" in sys.modules:
            log.warning(
                "mujoco was imported before MUJOCO_GL was set, so it keeps its default (glfw) GL "
                "backend, which needs a display; set MUJOCO_GL=egl before importing mujoco"
            )
        os.environ["MUJOCO_GL"] = chosen = "egl"
        log.info("MUJOCO_GL unset: rendering MetaWorld with MUJOCO_GL=egl")
    else:
        log.info("rendering MetaWorld with MUJOCO_GL=%s", chosen)
    return chosen


N_GOALS = 50
"""Configurations in an MT1 task set (MetaWorld's ``_N_GOALS``)."""


@functools.cache
def task_set(task: str, task_seed: int) -> tuple[Task, ...]:
    """The MT1 task set of `task` (`N_GOALS` configurations) built from `task_seed`, the run's
    seed; cached because a build takes about 0.8 s and every env of a process shares it."""
    gl_backend()
    import metaworld

    tasks = tuple(metaworld.MT1(ENV_NAMES[task], seed=task_seed).train_tasks)
    assert len(tasks) == N_GOALS, f"MT1({task!r}) gave {len(tasks)} tasks, not {N_GOALS}"
    return tasks


class MetaWorldSim:
    """A MetaWorld MT1 task with the paper's two cameras.

    `tasks` is the run's task set (`task_set(task, task_seed)`); `task_index` is the entry the
    current episode uses (-1 before the first reset). `seed`, this env's own seed, is not used:
    everything random in an episode comes from the seed given to `reset`.
    """

    def __init__(
        self, *, task: str, image_size: int, render: str, seed: int, task_seed: int = 0
    ) -> None:
        del seed
        gl_backend()
        self.tasks = task_set(task, task_seed)
        self.task_index = -1
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self._mujoco = mujoco
        self.image_size = image_size
        self.render_mode = render
        # The class itself, not gym.make("Meta-World/MT1"): that would build a second MT1 from
        # its own seed (0.8 s) and wrap the env in wrappers that pick the goal themselves.
        self.sawyer: Any = ALL_V3_ENVIRONMENTS[ENV_NAMES[task]]()  # MetaWorld's SawyerXYZEnv
        model = self.sawyer.model
        cam = {
            k: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, v)
            for k, v in _STOCK_CAMERAS.items()
        }
        model.cam_pos[cam["first_person"]] = FIRST_PERSON_POS
        model.cam_fovy[cam["first_person"]] = FIRST_PERSON_FOVY
        model.cam_fovy[cam["third_person"]] = THIRD_PERSON_FOVY
        self._cam_ids = cam
        if render == "fast":
            size = image_size
            model.vis.quality.offsamples = 0
            model.vis.global_.offwidth = model.vis.global_.offheight = size
        else:
            size = PAPER_RENDER_SIZE
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self._renderer: Any = mujoco.Renderer(model, height=size, width=size)
        if render == "fast":
            for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
                self._renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._obs = np.zeros(39)

    def reset(self, seed: int) -> None:
        # Uniform with replacement over the run's set, as the official random.choice(env.tasks).
        self.task_index = int(np.random.default_rng(seed).integers(len(self.tasks)))
        self.sawyer.set_task(self.tasks[self.task_index])
        # The four tasks draw nothing else at reset (the configuration is frozen by set_task);
        # seeding keeps any other draw of MetaWorld's on the episode seed too.
        self.sawyer.seed(seed)
        self._obs, _ = self.sawyer.reset()

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self._obs, reward, _, _, info = self.sawyer.step(action)
        return float(reward), bool(info["success"])

    def render(self, camera: str) -> NDArray[np.uint8]:
        self._renderer.update_scene(self.sawyer.data, camera=self._cam_ids[camera])
        img = self._renderer.render()
        if camera == "third_person":
            img = img[::-1, ::-1]
        if self.render_mode == "paper":
            from PIL import Image

            s = self.image_size
            return np.asarray(Image.fromarray(img).resize((s, s), Image.Resampling.BOX))
        return np.ascontiguousarray(img)

    def proprio(self) -> NDArray[np.float32]:
        return np.asarray(self._obs[:4], np.float32)

    def goal(self) -> NDArray[np.float64]:
        return np.asarray(self.sawyer._target_pos, np.float64).copy()

    def hand_position(self) -> NDArray[np.float64]:
        return np.asarray(self.sawyer.get_endeff_pos(), np.float64)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sawyer.close()
