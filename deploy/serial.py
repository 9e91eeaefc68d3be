"""Serial mode: learner, actors and evaluators in one process, deterministic for a seed.

The design in full: docs/design/deploy.serial.md.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from actors.worker import ActorLoop, EvaluatorLoop
from learner.worker import LearnerLoop
from mvd.config import RunConfig, eval_camera_sets, train_cameras
from protocol.messages import EvalResult
from protocol.transport import InProcessBus, InProcessTransport
from runtime.process import torch_threads


def run_serial(cfg: RunConfig, *, show_progress: bool = True) -> list[EvalResult]:
    """Train `cfg.total_steps` env steps and evaluate every camera set; returns the results
    in the order they were made."""
    torch.manual_seed(cfg.seed)
    torch_threads(cfg.agent.threads)
    bus = InProcessBus()
    learner = LearnerLoop(
        cfg,
        InProcessTransport(bus),
        resume=False,
        progress_every_s=0.0,
        idle_s=0.0,
        updates_per_tick=None,
        done_wait_s=0.0,
    )
    actors: list[ActorLoop] = []
    evaluators: list[EvaluatorLoop] = []
    results: list[EvalResult] = []

    def tick_evaluators() -> None:
        for ev in list(live_evals):
            before = len(ev.results)
            if not ev.tick():
                live_evals.remove(ev)
            results.extend(ev.results[before:])

    bar = Progress(
        TextColumn("[bold]serial[/] {task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} env steps"),
        TimeElapsedColumn(),
        disable=not show_progress,
    )
    t0 = time.monotonic()
    try:  # every role built is closed, the learner last (its final checkpoint)
        for k in range(max(1, cfg.actor.num_actors)):
            actors.append(ActorLoop(cfg, k, InProcessTransport(bus), wait_s=0.0))
        for cams in eval_camera_sets(cfg):
            evaluators.append(EvaluatorLoop(cfg, cams, InProcessTransport(bus), wait_s=0.0))
        live_evals, live_actors = list(evaluators), list(actors)
        with bar:
            task = bar.add_task(cfg.run_id, total=cfg.total_steps)
            # Past the budget the learner announces `done`: actors stop, evaluators make their
            # final evaluation, whose results the learner still reads (TensorBoard).
            while not learner.finished or live_evals:
                tick_evaluators()
                for actor in list(live_actors):
                    if not actor.tick():
                        live_actors.remove(actor)
                learner.tick()
                bar.update(task, completed=learner.learner.counters.env_steps)
    finally:
        for actor in actors:
            actor.close()
        for ev in evaluators:
            ev.close()
        learner.close()  # the final checkpoint (with the replay when learner.save_replay)
    if show_progress:
        _summary(cfg, results, time.monotonic() - t0, learner.path)
    return results


def _summary(cfg: RunConfig, results: list[EvalResult], wall_s: float, path: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"serial run {cfg.run_id}: final evaluation ({wall_s:.0f} s)")
    for col in ("camera set", "env step", "policy", "return", "success"):
        table.add_column(col)
    last: dict[str, EvalResult] = {}
    for r in results:
        last[r.camera_set] = r
    for name, r in last.items():
        table.add_row(
            name,
            str(r.env_step),
            str(r.policy_version),
            f"{r.mean_return:.2f}",
            f"{r.success_rate:.2f}",
        )
    Console().print(table)
    Console().print(f"run folder: {path} (cameras trained: {', '.join(train_cameras(cfg))})")
