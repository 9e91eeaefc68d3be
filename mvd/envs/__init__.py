"""Multi-camera simulators with the gymnasium API.

``make(task, ...)`` builds an env whose observation is ``{camera: uint8 (3 * frame_stack, H, W)}``
(+ ``"proprio"``); see `mvd.envs.core` for the episode protocol and `mvd.envs.specs` for the
tasks. Simulators (pybullet, mujoco) are imported only when a task of theirs is built: importing
this package registers the gymnasium ids (``mvd/PandaReach-v0``, ...) with string entry points
and nothing else.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

from gymnasium.envs.registration import register, registry

from mvd.envs.core import MultiViewEnv, Render, Simulator, make
from mvd.envs.specs import TASKS, TaskSpec, check_cameras, task_spec

if TYPE_CHECKING:
    import gymnasium as gym

    from mvd.types import ObsSpec


class EnvSettings(Protocol):
    """The fields `make_from_config` reads; `mvd.config.EnvConfig` is the one in use (typed
    structurally so that the simulators do not depend on the config module)."""

    @property
    def task(self) -> str: ...
    @property
    def cameras(self) -> tuple[str, ...]: ...
    @property
    def image_size(self) -> int: ...
    @property
    def frame_stack(self) -> int: ...
    @property
    def action_repeat(self) -> int: ...
    @property
    def proprio(self) -> bool: ...
    @property
    def render(self) -> Render: ...


def make_from_config(env_cfg: EnvSettings, seed: int, *, task_seed: int) -> MultiViewEnv:
    """`make` with every setting from an `mvd.config.EnvConfig` (empty cameras = every
    camera); `task_seed` is the run's seed (`RunConfig.seed`), `seed` this env's."""
    return make(
        env_cfg.task,
        cameras=env_cfg.cameras or None,
        image_size=env_cfg.image_size,
        frame_stack=env_cfg.frame_stack,
        action_repeat=env_cfg.action_repeat,
        seed=seed,
        proprio=env_cfg.proprio,
        render=env_cfg.render,
        task_seed=task_seed,
    )


def obs_spec(env: gym.Env[Any, Any]) -> ObsSpec:
    """The `ObsSpec` of an env from `make` (wrappers such as gymnasium's are looked through)."""
    from mvd.types import ObsSpec  # imports torch: kept out of `import mvd.envs`

    base = env.unwrapped
    if not isinstance(base, MultiViewEnv):
        raise TypeError(f"obs_spec needs an env from mvd.envs.make, got {type(base).__name__}")
    return ObsSpec(
        cameras=base.cameras,
        image_shape=(3 * base.frame_stack, base.image_size, base.image_size),
        action_dim=base.task.action_dim,
        proprio_dim=base.task.proprio_dim if base.use_proprio else 0,
    )


def obs_spec_of(env_cfg: EnvSettings) -> ObsSpec:
    """The `ObsSpec` of the env `make_from_config(env_cfg, ...)` builds, from the settings
    alone: no simulator is started (the learner and the policy server size their networks
    with it; tests/test_policy_server.py checks it against `obs_spec` for every preset)."""
    from mvd.types import ObsSpec

    t = task_spec(env_cfg.task)
    side = env_cfg.image_size
    return ObsSpec(
        cameras=tuple(env_cfg.cameras) or t.cameras,
        image_shape=(3 * env_cfg.frame_stack, side, side),
        action_dim=t.action_dim,
        proprio_dim=t.proprio_dim if env_cfg.proprio else 0,
    )


for _spec in TASKS.values():
    if _spec.gym_id not in registry:
        # episode_steps is enforced by the env itself (it counts env steps, not decisions).
        register(id=_spec.gym_id, entry_point="mvd.envs.core:make", kwargs={"task": _spec.name})

__all__ = [
    "TASKS",
    "EnvSettings",
    "MultiViewEnv",
    "Render",
    "Simulator",
    "TaskSpec",
    "check_cameras",
    "make",
    "make_from_config",
    "obs_spec",
    "obs_spec_of",
    "task_spec",
]
