"""MetaWorld 3.x tasks (MuJoCo) with the paper's two cameras, patched on the loaded model.

Goals, as the official MVD code and Meta-World's MT1 protocol have them: one MT1 task set per
run, ``metaworld.MT1(env_name, seed=task_seed)`` (50 goal and object configurations) built
from the run's seed, so that the actors, the evaluators and the learner of a run share it and
evaluation uses the configurations trained on. Each episode takes one configuration, uniformly
and with replacement, from its episode seed: ``np.random.default_rng(seed).integers(50)`` in
`MetaWorldSim.reset`. (The official code builds ``MT1(task, seed=cfg.seed)`` for both its train
and its eval env and calls ``env.set_task(random.choice(env.tasks))`` before every reset, Python's
global ``random`` seeded with the run seed: the same set and the same uniform draw.) Building
the set takes about 0.8 s (50 resets of a throw-away env), so it is built once per process and
task seed (`task_set`); a configuration is then a `set_task` (unpickling a small dict) before
the reset. Episodes are 500 steps, never terminated. Proprio = hand xyz + gripper opening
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

v3 (installed: metaworld 3.1.1, MuJoCo 3.3.0) against v2 (the paper's; the official code
vendored Farama Metaworld 185775b1 and ran MuJoCo 2.3.7), table in docs/metaworld-v3-vs-v2.md:
- Same on soccer, basketball, pick-place and peg-insert-side: the reward (v3's default
  ``reward_function_version="v2"`` is v2's reward line for line), the success tests and their
  thresholds (soccer and pick-place: object within 0.07 of the goal; basketball: 0.08, z
  weighted 2; peg: peg head within 0.07, y and z weighted 2), object and goal ranges, 500-step
  episodes truncated and never terminated, action scale and hand bounds. So "success" means the
  same and the wrapper changes nothing.
- v3 runs ``mj_forward`` before it reads the observation after each step; v2 read positions one
  physics substep (2.5 ms of the 12.5 ms step) old. Reward and success follow the observation.
- v3's reset runs ``reset_model`` twice, so building MT1 draws two configurations per reset and
  the same seed should give a different 50-set than v2 (same distribution).
- The physics engine: MuJoCo 3.3.0 against 2.3.7 (contact handling differs between MuJoCo
  releases; metaworld 3.1.1 pins 3.3.0 for that reason). Not something a wrapper can undo.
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
