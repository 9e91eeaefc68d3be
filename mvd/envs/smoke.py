"""A synthetic two-camera task with no simulator, for tests and CI.

A point mass in the square [-1, 1]^2 moves by `STEP_SIZE` * action per step towards a goal drawn
from four corners; dense reward -distance, success within `SUCCESS_RADIUS`; 20 steps. Two
cameras see the same scene differently: ``cam_a`` draws the agent (red) and goal (green) dots at
their positions on a dark background; ``cam_b`` draws them mirrored across the diagonal (x and y
swapped) on a light background. Dots scale with the image, so the task reads at 16x16. Proprio
is the agent's xy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

GOALS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
"""The four goals an episode draws from (few, so that SAC learns it in a few hundred steps)."""
STEP_SIZE = 0.25
SUCCESS_RADIUS = 0.25
"""Success: the agent's centre within 2 px of the goal's at 16 px (a pixel is 0.125): the dots
overlap. At 0.15 (1.2 px) SAC-AE from 16-px frames hovered at the edge for thousands of steps
(final-step success 0.5-0.8, measured), too slow for the suite's learning test."""
START_RANGE = 0.25
"""The agent starts uniformly in [-START_RANGE, START_RANGE]^2."""
AGENT_RADIUS = 0.11
GOAL_RADIUS = 0.16
"""Dot radii as fractions of the image side (about 2 and 2.5 px at 16 px): the goal is the larger
dot, so that it still shows as a ring around the agent when the agent sits on it."""

_BACKGROUND = {"cam_a": (25, 25, 60), "cam_b": (205, 205, 165)}
_AGENT_RGB = (235, 50, 50)
_GOAL_RGB = (40, 200, 40)


class SmokeSim:
    """The smoke task's `Simulator`."""

    def __init__(
        self, *, task: str, image_size: int, render: str, seed: int, task_seed: int = 0
    ) -> None:
        del task, render, seed, task_seed  # one look; all randomness comes per episode in reset()
        self.image_size = image_size
        # World coordinates of each pixel centre: x grows to the right, y grows upwards.
        c = (np.arange(image_size) + 0.5) / image_size * 2.0 - 1.0
        self._px, self._py = np.meshgrid(c, -c)
        self._pos = np.zeros(2)
        self._goal = GOALS[0].copy()

    def reset(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self._goal = GOALS[rng.integers(len(GOALS))].copy()
        self._pos = rng.uniform(-START_RANGE, START_RANGE, 2)

    def step(self, action: NDArray[np.float32]) -> tuple[float, bool]:
        self._pos = np.clip(self._pos + STEP_SIZE * action.astype(np.float64), -1.0, 1.0)
        d = float(np.linalg.norm(self._pos - self._goal))
        return -d, d < SUCCESS_RADIUS

    def render(self, camera: str) -> NDArray[np.uint8]:
        img = np.empty((self.image_size, self.image_size, 3), np.uint8)
        img[:] = _BACKGROUND[camera]
        for (x, y), radius, rgb in (
            (self._goal, GOAL_RADIUS, _GOAL_RGB),
            (self._pos, AGENT_RADIUS, _AGENT_RGB),
        ):
            if camera == "cam_b":
                x, y = y, x
            r = 2.0 * radius  # in world units: the image spans 2 of them
            img[(self._px - x) ** 2 + (self._py - y) ** 2 <= r**2] = rgb
        return img

    def proprio(self) -> NDArray[np.float32]:
        return self._pos.astype(np.float32)

    def goal(self) -> NDArray[np.float64]:
        return self._goal.copy()

    def close(self) -> None:
        pass
