"""Serial mode: learner, actors and evaluators in one process, deterministic for a seed.

The same role objects as the cluster (`learner.core.Learner`, `actors.actor.Actor`,
`actors.evaluator.Evaluator`), stepped round-robin in a fixed order. Every message travels as it
would in the cluster, through the in-process transport: encoded, published on its key,
received, validated and decoded (`Wire`), so serial runs exercise the wire format too. This is
the debugging story: a failure here reproduces exactly with the same seed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TypeVar

import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from actors.actor import Actor
from actors.evaluator import Evaluator, eval_row
from learner.core import Learner
from learner.worker import TrainingEpisodes, WindowRate
from mvd.config import RunConfig, eval_camera_sets, save_config, train_cameras
from mvd.process import torch_threads
from mvd.runlog import EPISODE_COLUMNS, EVAL_COLUMNS, PROGRESS_COLUMNS, CsvLog, Scalars, run_dir
from protocol import encode, keys
from protocol.codec import Limits
from protocol.messages import EvalResult
from protocol.messages import Progress as ProgressMsg
from protocol.receive import ReceiveCounters, receive
from protocol.transport import InProcessBus, InProcessTransport

M = TypeVar("M")


class Wire:
    """One in-process bus for the whole run: `send` publishes a message on its key and returns
    what the receiving side decodes (the publish is delivered synchronously)."""

    def __init__(self, cfg: RunConfig) -> None:
        self.run = cfg.run_id
        self.codec = cfg.network.codec
        self.limits = Limits(cameras=frozenset(train_cameras(cfg)))
        self.counters = ReceiveCounters()
        self.transport = InProcessTransport(InProcessBus())
        self.sub = self.transport.subscribe(keys.run_all_key(self.run), maxsize=16)

    def send(self, key: str, msg: M) -> M:
        self.transport.publish(key, encode(msg, codec=self.codec))  # type: ignore[arg-type]
        (received,) = receive(self.sub, self.limits, self.run, self.counters)
        return received  # type: ignore[return-value]

    def close(self) -> None:
        self.transport.close()


def run_serial(cfg: RunConfig, *, show_progress: bool = True) -> list[EvalResult]:
    """Train `cfg.total_steps` env steps and evaluate every camera set; returns the results."""
    torch.manual_seed(cfg.seed)
    torch_threads(cfg.agent.threads)
    path = run_dir(cfg.runs_dir, cfg.run_id)
    save_config(cfg, path / "config.json")
    progress_log = CsvLog(path / "progress.csv", PROGRESS_COLUMNS)
    eval_log = CsvLog(path / "eval.csv", EVAL_COLUMNS)
    episode_log = CsvLog(path / "episodes.csv", EPISODE_COLUMNS)
    episodes = TrainingEpisodes()
    rate = WindowRate()
    scalars = Scalars(path / "tb")
    bus = Wire(cfg)
    run = cfg.run_id

    actors = [Actor(cfg, k) for k in range(max(1, cfg.actor.num_actors))]
    learner = Learner(cfg, actors[0].spec)
    evaluators = [Evaluator(cfg, cams) for cams in eval_camera_sets(cfg)]
    results: list[EvalResult] = []

    def row(p: ProgressMsg) -> dict[str, float | int]:
        return {**learner.progress_row(p),
                "ingest_steps_per_s_window": rate.add(time.monotonic(), p.env_steps),
                **episodes.columns()}  # fmt: skip

    def broadcast_weights() -> None:
        w = bus.send(keys.weights_key(run), learner.weights_message())
        for actor in actors:
            actor.on_weights(w)
        for ev in evaluators:
            ev.on_weights(w)

    def run_evaluations(done: bool) -> None:
        p = bus.send(keys.progress_key(run), learner.progress_message({}, done=done))
        for ev in evaluators:
            ev.on_progress(p)
            if ev.due():
                r = bus.send(keys.eval_key(run, ev.camera_set), ev.evaluate())
                results.append(r)
                eval_log.append(eval_row(r))
                scalars.add(
                    {f"eval/{r.camera_set}/success": r.success_rate,
                     f"eval/{r.camera_set}/return": r.mean_return},
                    r.env_step,
                )  # fmt: skip

    broadcast_weights()
    bar = Progress(
        TextColumn("[bold]serial[/] {task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} env steps"),
        TimeElapsedColumn(),
        disable=not show_progress,
    )
    t0 = time.monotonic()
    with bar:
        task = bar.add_task(cfg.run_id, total=cfg.total_steps)
        while learner.counters.env_steps < cfg.total_steps:
            run_evaluations(done=False)
            progress = bus.send(keys.progress_key(run), learner.progress_message({}))
            for actor in actors:
                actor.on_progress(progress)
                if learner.counters.env_steps >= cfg.total_steps:
                    break
                chunk = actor.step()
                if chunk is not None:
                    received = bus.send(keys.transitions_key(run, actor.name), chunk)
                    if learner.ingest(received):
                        ended = episodes.add(received, learner.counters.env_steps)
                        if ended is not None:
                            episode_log.append(ended)
            while learner.may_update():
                stats = learner.maybe_update()
                if learner.weights_due():
                    broadcast_weights()
                if stats:
                    p = learner.progress_message({})
                    progress_log.append(row(p))
                    scalars.add(stats, learner.counters.updates, prefix="train/")
            bar.update(task, completed=learner.counters.env_steps)
        while learner.may_update():  # finish the updates the budget allows
            learner.maybe_update()
    broadcast_weights()
    progress_log.append(row(learner.progress_message({}, done=True)))
    run_evaluations(done=True)
    learner.save_checkpoint(path / "checkpoints")  # with the replay when learner.save_replay
    scalars.close()
    bus.close()
    for actor in actors:
        actor.close()
    for ev in evaluators:
        ev.close()
    if show_progress:
        _summary(cfg, results, time.monotonic() - t0, path)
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
