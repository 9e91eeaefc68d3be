"""Pictures of every camera of a task, after a few random steps (``mvd-cluster envs show``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mvd.envs.core import make
from mvd.envs.specs import task_spec


def camera_views(
    task: str, *, steps: int = 5, seed: int = 0, image_size: int = 84
) -> dict[str, NDArray[np.uint8]]:
    """Each camera's (H, W, 3) image after `steps` seeded uniform random actions."""
    env = make(task, image_size=image_size, seed=seed, frame_stack=1)
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs, *_ = env.step(env.action_space.sample())
        return {cam: obs[cam].transpose(1, 2, 0) for cam in env.cameras}
    finally:
        env.close()


def camera_grid(task: str, *, steps: int = 5, seed: int = 0, image_size: int = 84) -> np.ndarray:
    """Every camera of `task` side by side in the task's camera order: (H, W * cameras, 3)."""
    views = camera_views(task, steps=steps, seed=seed, image_size=image_size)
    return np.concatenate(list(views.values()), axis=1)


def save_camera_grid(
    tasks: str | Sequence[str],
    path: str | Path,
    *,
    steps: int = 5,
    seed: int = 0,
    image_size: int = 84,
) -> Path:
    """A PNG with one row per task (titled) and one panel per camera; returns its path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = [tasks] if isinstance(tasks, str) else list(tasks)
    for name in names:
        task_spec(name)  # unknown names fail before any simulator starts
    columns = max(len(task_spec(n).cameras) for n in names)
    fig = Figure(figsize=(2.2 * columns, 2.4 * len(names)), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(names), columns, squeeze=False)
    for row, name in enumerate(names):
        views = camera_views(name, steps=steps, seed=seed, image_size=image_size)
        for col in range(columns):
            ax = axes[row][col]
            ax.set_axis_off()
            if col < len(views):
                cam, img = list(views.items())[col]
                ax.imshow(img, interpolation="nearest")
                ax.set_title(f"{name}\n{cam}" if col == 0 else f"\n{cam}", fontsize=8)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
