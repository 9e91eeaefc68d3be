"""MetaWorld 3.x tasks (MuJoCo) with the paper's two cameras, patched on the loaded model.

Each env is ``gym.make("Meta-World/MT1", env_name=..., seed=seed)``: MT1's 50 goal configurations
are drawn from `seed`, and every reset picks one at random (a new goal every episode), from the
episode seed. Episodes are 500 steps, never terminated. Proprio = hand xyz + gripper opening
(MetaWorld's observation [0:4]) of the same step as the image.

Cameras (the official code added them to its vendored XML; here the stock ones are edited on the
loaded model, so MetaWorld is used as installed):
- ``first_person``: the stock ``gripperPOV`` on the hand body, moved to pos (0.045, -0.06, 0)
  with fovy 100.
- ``third_person``: the stock ``corner2`` with fovy 25. Its up vector points down, so its image
  is rotated by 180 degrees to stand upright. (The official code flipped it vertically only,
  which leaves it mirrored left to right.)

Render modes, one ``mujoco.Renderer`` per env (closed by `close`):
- "fast": shadows, reflections, skybox and MSAA off, offscreen buffer = image size (about 8 ms
  per image on a 2-core CPU).
- "paper": MuJoCo's default settings at 480x480 (the official code's size), area-resized to the
  image size (about 100 ms per image on CPU).
The GL backend is ``$MUJOCO_GL``; when unset it is set to "egl" (headless; Mesa llvmpipe on a
CPU machine, the GPU where there is one) before mujoco is imported.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import warnings
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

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


class MetaWorldSim:
    """A MetaWorld MT1 task with the paper's two cameras."""

    def __init__(
        self, *, task: str, image_size: int, render: str, seed: int, task_seed: int = 0
    ) -> None:
        gl_backend()
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers Meta-World/MT1)
        import mujoco

        self._mujoco = mujoco
        self.image_size = image_size
        self.render_mode = render
        # gymnasium's passive checker complains about MetaWorld's spaces ("Box observation space
        # maximum and minimum values are equal", "obs is not within the observation space"):
        # harmless (feasibility.md), so it is left out, and its messages filtered should it run.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*Box observation space maximum and minim")
            warnings.filterwarnings("ignore", message=".*is not within the observation space")
            self.env = gym.make(
                "Meta-World/MT1", env_name=ENV_NAMES[task], seed=seed, disable_env_checker=True
            )
        self.sawyer: Any = cast(Any, self.env.unwrapped)  # MetaWorld's SawyerXYZEnv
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
        # MT1's task wrapper picks this episode's goal with the env's generator *before* it
        # passes reset(seed) on, so the generator is seeded here rather than through reset.
        self.sawyer.seed(seed)
        self._obs, _ = self.env.reset()

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self._obs, reward, _, _, info = self.env.step(action)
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
        self.env.close()
