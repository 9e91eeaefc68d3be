"""The multi-camera env every task shares: cameras, frame stacks, action repeat, success flags.

The design in full: docs/design/mvd.envs.core.md.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from numpy.typing import NDArray

from mvd.envs.specs import TaskSpec, check_cameras, task_spec

Render = Literal["fast", "paper"]
RENDER_MODES: tuple[Render, ...] = ("fast", "paper")


class Simulator(Protocol):
    """One task's physics and cameras, stepped one env step at a time.

    The loop it sits in (`MultiViewEnv`)::

        sim.reset(episode_seed)
        frames = {cam: sim.render(cam) for cam in cameras}
        while not (terminated or truncated):
            reward, success = sim.step(action)      # k times under action repeat
            frames = {cam: sim.render(cam) for cam in cameras}
    """

    def reset(self, seed: int) -> None:
        """Start an episode; `seed` decides everything random in it."""

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        """One env step with an action in [-1, 1]; returns (reward, success)."""

    def render(self, camera: str) -> NDArray[np.uint8]:
        """The camera's image of the current state, (H, W, 3) uint8 at the env's image size."""

    def proprio(self) -> NDArray[np.float32]:
        """Proprioceptive state of the current step (empty when the task has none)."""

    def goal(self) -> NDArray[np.float64]:
        """The episode's goal (a position), for tests and debugging."""

    def close(self) -> None:
        """Free the simulator (physics client, GL context)."""


# Which class builds each task, as "module:attribute" so that no simulator is imported before it
# is needed. Each is called as cls(task=..., image_size=..., render=..., seed=..., task_seed=...).
_SIMULATORS: dict[str, str] = {
    "panda-reach": "mvd.envs.panda:ReachSim",
    "panda-cube-grasp": "mvd.envs.cube_grasp:CubeGraspSim",
    "panda-cube-grasp-shaped": "mvd.envs.cube_grasp:CubeGraspSim",
    "metaworld-soccer": "mvd.envs.metaworld_tasks:MetaWorldSim",
    "metaworld-basketball": "mvd.envs.metaworld_tasks:MetaWorldSim",
    "metaworld-pick-place": "mvd.envs.metaworld_tasks:MetaWorldSim",
    "metaworld-peg-insert": "mvd.envs.metaworld_tasks:MetaWorldSim",
    "smoke": "mvd.envs.smoke:SmokeSim",
}

# Defaults of each family where make() is given None: (frame_stack, proprio). The paper stacks 3
# frames and appends proprio on MetaWorld only. action_repeat defaults to 1 everywhere (see above).
_FAMILY_DEFAULTS: dict[str, tuple[int, bool]] = {
    "panda": (1, False),
    "metaworld": (3, True),
    "smoke": (1, False),
}


class MultiViewEnv(gym.Env[dict[str, Any], NDArray[np.float32]]):
    """A gymnasium env over a `Simulator`: dict observation of stacked camera frames (+ proprio).

    Build it with `mvd.envs.make`. `sim` is the simulator underneath (benchmarks step it without
    rendering); `cameras`, `frame_stack`, `action_repeat` and `use_proprio` are what it was
    built with.
    """

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium declares it a plain attribute)
    observation_space: spaces.Dict  # a Box per camera (+ "proprio")

    def __init__(
        self,
        sim: Simulator,
        spec: TaskSpec,
        *,
        cameras: tuple[str, ...],
        image_size: int,
        frame_stack: int,
        action_repeat: int,
        use_proprio: bool,
        seed: int,
    ) -> None:
        self.sim = sim
        self.task = spec
        self.cameras = cameras
        self.image_size = image_size
        self.frame_stack = frame_stack
        self.action_repeat = action_repeat
        self.use_proprio = use_proprio
        image_space = spaces.Box(0, 255, (3 * frame_stack, image_size, image_size), np.uint8)
        obs_spaces: dict[str, spaces.Space[Any]] = {cam: image_space for cam in cameras}
        if use_proprio:
            obs_spaces["proprio"] = spaces.Box(-np.inf, np.inf, (spec.proprio_dim,), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (spec.action_dim,), np.float32)
        self._np_random, self._np_random_seed = seeding.np_random(seed)
        self.action_space.seed(seed)
        self._stacks = {
            cam: np.zeros((3 * frame_stack, image_size, image_size), np.uint8) for cam in cameras
        }
        self._t = -1  # env steps this episode; -1 before the first reset
        self._over = False  # terminated or truncated: step() needs a reset first
        self._any_success = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        self.sim.reset(int(self.np_random.integers(0, 2**31 - 1)))
        self._t = 0
        self._over = False
        self._any_success = False
        for cam in self.cameras:
            # The stack starts as copies of the first frame (DrQ/SAC-AE convention).
            self._stacks[cam][:] = np.tile(self._frame(cam), (self.frame_stack, 1, 1))
        return self._obs(), {"is_success": False, "any_success": False}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[dict[str, NDArray[Any]], float, bool, bool, dict[str, Any]]:
        if self._t < 0:
            raise RuntimeError("call reset() before step()")
        if self._over:
            raise RuntimeError(f"episode over after {self._t} env steps: call reset()")
        a = np.clip(np.asarray(action, np.float32).reshape(self.action_space.shape), -1.0, 1.0)
        reward, success, terminated = 0.0, False, False
        for _ in range(self.action_repeat):
            r, success = self.sim.step(a)
            reward += r
            self._any_success |= success
            self._t += 1
            terminated = success and self.task.ends_on_success
            if terminated or self._t >= self.task.episode_steps:
                break
        for cam in self.cameras:
            stack = self._stacks[cam]
            stack[:-3] = stack[3:]  # drop the oldest frame (numpy handles the overlap)
            stack[-3:] = self._frame(cam)
        truncated = self._t >= self.task.episode_steps
        self._over = terminated or truncated
        info = {"is_success": bool(success), "any_success": self._any_success}
        return self._obs(), float(reward), bool(terminated), truncated, info

    def close(self) -> None:
        self.sim.close()

    def _frame(self, camera: str) -> NDArray[np.uint8]:
        return self.sim.render(camera).transpose(2, 0, 1)

    def _obs(self) -> dict[str, NDArray[Any]]:
        obs: dict[str, NDArray[Any]] = {cam: self._stacks[cam].copy() for cam in self.cameras}
        if self.use_proprio:
            obs["proprio"] = self.sim.proprio().astype(np.float32)
        return obs


def make(
    task: str,
    *,
    cameras: Sequence[str] | None = None,
    image_size: int = 84,
    frame_stack: int | None = None,
    action_repeat: int | None = None,
    seed: int = 0,
    proprio: bool | None = None,
    render: Render | None = None,
    task_seed: int = 0,
) -> MultiViewEnv:
    """A multi-camera env of `task` (see `mvd.envs.specs.TASKS`).

    None picks the task's default: every camera (an empty list too, as in `EnvConfig`);
    frame_stack 1 (Panda, smoke) or 3 (MetaWorld);
    action_repeat 1; proprio False (Panda, smoke) or True (MetaWorld); render "fast" (low-poly
    Panda meshes without shadows; MuJoCo without shadows, reflections, skybox and MSAA).
    render "paper" is the official look: stock Panda meshes with shadows; MuJoCo's default
    settings at 480x480, area-resized to `image_size`. "fast" (the default: the same scene, views
    and colours, far cheaper on a CPU, BENCHMARKS.md) renders straight at `image_size`.
    `task_seed` is the run's: what every process of a run must agree on (MetaWorld's set of 50
    goal configurations); `seed` is this env's (its episodes).
    Unknown task or camera names raise a ValueError that lists the known ones.
    """
    spec = task_spec(task)
    cams = check_cameras(task, tuple(cameras)) if cameras else spec.cameras
    fs_default, proprio_default = _FAMILY_DEFAULTS[spec.family]
    frame_stack = fs_default if frame_stack is None else frame_stack
    action_repeat = 1 if action_repeat is None else action_repeat
    use_proprio = proprio_default if proprio is None else proprio
    render = "fast" if render is None else render
    if render not in RENDER_MODES:
        raise ValueError(f"render={render!r}: known render modes: {', '.join(RENDER_MODES)}")
    for name, value in (
        ("image_size", image_size),
        ("frame_stack", frame_stack),
        ("action_repeat", action_repeat),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}={value!r}: expected an integer >= 1")
    if use_proprio and spec.proprio_dim == 0:
        raise ValueError(f"task {task!r} offers no proprio (proprio=True asked for it)")
    module, _, attr = _SIMULATORS[task].partition(":")
    sim_cls = getattr(importlib.import_module(module), attr)
    sim = sim_cls(task=task, image_size=image_size, render=render, seed=seed, task_seed=task_seed)
    return MultiViewEnv(
        sim,
        spec,
        cameras=cams,
        image_size=image_size,
        frame_stack=frame_stack,
        action_repeat=action_repeat,
        use_proprio=use_proprio,
        seed=seed,
    )
