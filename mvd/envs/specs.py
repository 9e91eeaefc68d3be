"""Static facts about each task: cameras, episode length, action size, proprio.

Kept apart from the simulators so that configs, the CLI and the wire can validate camera names
without importing pybullet or mujoco.
"""

from __future__ import annotations

from dataclasses import dataclass

from mvd.suggest import did_you_mean

PANDA_CAMERAS = ("first_person", "third_person_front", "third_person_side")
METAWORLD_CAMERAS = ("first_person", "third_person")


@dataclass(frozen=True)
class TaskSpec:
    """What a task looks like from the outside.

    `episode_steps` counts env steps (after action repeat: agent decisions per episode are
    `episode_steps // action_repeat`).
    """

    name: str
    gym_id: str
    cameras: tuple[str, ...]
    episode_steps: int
    action_dim: int
    proprio_dim: int
    """Size of the proprioceptive vector when the task uses it (0: never offered)."""
    family: str
    """"panda", "metaworld" or "smoke": which simulator module builds it."""
    ends_on_success: bool = False
    """The step that succeeds ends the episode (terminated); otherwise every episode runs
    `episode_steps` env steps and is truncated."""


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("panda-reach", "mvd/PandaReach-v0", PANDA_CAMERAS, 50, 3, 0, "panda"),
        # Hsu et al. 2022's task: 40 steps, ends on success (mvd.envs.cube_grasp).
        TaskSpec(
            "panda-cube-grasp",
            "mvd/PandaCubeGrasp-v0",
            PANDA_CAMERAS,
            40,
            4,
            0,
            "panda",
            ends_on_success=True,
        ),
        # Our earlier shaped variant: 50 steps, no termination.
        TaskSpec(
            "panda-cube-grasp-shaped",
            "mvd/PandaCubeGraspShaped-v0",
            PANDA_CAMERAS,
            50,
            4,
            0,
            "panda",
        ),
        TaskSpec(
            "metaworld-soccer", "mvd/MetaWorldSoccer-v0", METAWORLD_CAMERAS, 500, 4, 4, "metaworld"
        ),
        TaskSpec(
            "metaworld-basketball",
            "mvd/MetaWorldBasketball-v0",
            METAWORLD_CAMERAS,
            500,
            4,
            4,
            "metaworld",
        ),
        TaskSpec(
            "metaworld-pick-place",
            "mvd/MetaWorldPickPlace-v0",
            METAWORLD_CAMERAS,
            500,
            4,
            4,
            "metaworld",
        ),
        TaskSpec(
            "metaworld-peg-insert",
            "mvd/MetaWorldPegInsert-v0",
            METAWORLD_CAMERAS,
            500,
            4,
            4,
            "metaworld",
        ),
        # A cheap synthetic task for tests: two cameras look at a moving dot, no simulator.
        TaskSpec("smoke", "mvd/Smoke-v0", ("cam_a", "cam_b"), 20, 2, 2, "smoke"),
    )
}


def task_spec(name: str) -> TaskSpec:
    """The spec of a task; a clear ValueError listing the known tasks otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(
            f"unknown task {name!r}{did_you_mean([name], TASKS)}; known tasks: {', '.join(TASKS)}"
        ) from None


def check_cameras(task: str, cameras: tuple[str, ...]) -> tuple[str, ...]:
    """Validate a camera subset of `task` (order kept, no duplicates); returns it."""
    known = task_spec(task).cameras
    unknown = [c for c in cameras if c not in known]
    if unknown:
        raise ValueError(
            f"unknown camera(s) {', '.join(unknown)} for task {task!r}"
            f"{did_you_mean(unknown, known)}; known cameras: {', '.join(known)}"
        )
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras {cameras} name a camera twice")
    return cameras
