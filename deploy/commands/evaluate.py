"""`evaluate`: a camera subset of a live run (a joined evaluator) or offline from a checkpoint
or exported policy."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from deploy import options as o
from deploy.commands.common import (
    JoinPresetOpt,
    LastOpt,
    SourceHelp,
    check_cameras,
    check_live,
    describe,
    err,
    load_source,
    offline_fail,
    run_role_command,
)
from mvd.config import (
    ConfigError,
    RunConfig,
    camera_set_name,
    train_cameras,
)
from mvd.envs.specs import task_spec

if TYPE_CHECKING:
    from actors.offline import SetProgress


def evaluate(
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Evaluate offline, with no cluster and no Zenoh: " + SourceHelp,
            show_default=False,
        ),
    ] = None,
    cameras: Annotated[
        list[str] | None,
        typer.Option(
            help="Camera set to evaluate, cameras joined by + (default all). With --checkpoint: "
            "repeatable, and 'all', 'each', 'subsets' too (default the run's "
            "evaluator.camera_sets).",
            show_default=False,
        ),
    ] = None,
    preset_name: JoinPresetOpt = None,
    run: o.JoinRunOpt = None,
    connect: o.ConnectOpt = None,
    follow: Annotated[bool, typer.Option(help="Keep evaluating as the run goes on.")] = False,
    eval_episodes: o.EvalEpisodesOpt = None,
    episodes: Annotated[
        int | None,
        typer.Option(help="Episodes per camera set (as --eval-episodes).", show_default=False),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            help="With --checkpoint: env seed of the first episode (default: the live "
            "evaluator's first evaluation's, run seed + 1000000).",
            show_default=False,
        ),
    ] = None,
    csv: Annotated[
        Path | None,
        typer.Option(
            help="With --checkpoint: append the results here (default eval-offline.csv in the "
            "run folder or the exported folder).",
            show_default=False,
        ),
    ] = None,
    last: LastOpt = False,
    sampled: Annotated[
        bool,
        typer.Option(
            "--sampled",
            help="With --checkpoint: act with actions sampled from the policy (seeded) instead "
            "of its deterministic action, the paper's and the live evaluators' evaluation.",
        ),
    ] = False,
    fail: o.FailOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Evaluate a camera set (any subset of the training cameras), optionally with cameras
    failing during the episodes (--fail): of a running cluster (join it, fetch the latest
    weights), or offline from a checkpoint or exported policy (--checkpoint), with the live
    evaluator's episode loop."""
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes={episodes} is invalid: allowed an integer >= 1")
    if checkpoint is not None:
        _evaluate_offline(
            checkpoint,
            cameras,
            episodes or eval_episodes,
            seed,
            fail,
            csv,
            last,
            follow=follow,
            sampled=sampled,
        )
        return
    if sampled:
        raise ConfigError("--sampled is invalid here: allowed only with --checkpoint")
    if run is None and connect is None:
        raise ConfigError(
            "nothing to evaluate: pass --run RUN (join a running run; --connect ENDPOINT on "
            "another host) or --checkpoint PATH (a run folder, checkpoint or exported policy)"
        )
    if cameras is not None and len(cameras) > 1:
        raise ConfigError(
            f"--cameras={cameras!r} is invalid: allowed one camera subset when joining a live "
            "run (several with --checkpoint)"
        )
    eval_episodes = episodes or eval_episodes
    from deploy.runs import join_config

    cfg = join_config(
        runs_dir,
        run,
        preset_name,
        config_file,
        sets,
        connect=connect,
        role="evaluator",
        eval_episodes=eval_episodes,
        fail=fail,
    )
    cams = check_cameras(cameras[0] if cameras else None, cfg)
    o.check_fail_schedule(cfg)
    o.check_fail_leaves_camera(cfg.evaluator.fail_schedule, cams)
    check_live(cfg, connect)
    from actors.worker import run_evaluator

    # A joined evaluator has an id of its own: its rows never pass for (or overwrite) those of
    # the run's evaluator of the same camera set.
    name = f"eval-{camera_set_name(cams, train_cameras(cfg))}-joined{os.getpid()}"
    ev = cfg.evaluator
    err.print(
        f"joining run {cfg.run_id} as {name}: {ev.eval_episodes} episodes of up to "
        f"{task_spec(cfg.env.task).episode_steps} env steps on {len(cams)} camera(s) "
        + (f"every {ev.eval_every:,} env steps until the run ends" if follow else "once"),
        markup=False,
    )
    results = run_role_command(
        cfg,
        "evaluator",
        "evaluate",
        lambda t, stop: run_evaluator(cfg, cams, t, stop, follow=follow, name=name),
    )
    for r in results:
        print(
            f"{r.camera_set}: env step {r.env_step}, policy {r.policy_version}, "
            f"success {r.success_rate:.2f}, return {r.mean_return:.2f} ({r.episodes} episodes)"
            + (f", cameras failing: {r.fail_schedule}" if r.fail_schedule else "")
        )
    if not results:
        err.print("no evaluation ran: no weights or progress received from the learner")
        raise typer.Exit(1)


def _camera_sets(values: list[str] | None, cfg: RunConfig) -> list[tuple[str, ...]]:
    """--cameras of offline evaluation: camera subsets or 'all' / 'each' / 'subsets'."""
    from dataclasses import replace

    from mvd.config import eval_camera_sets

    if not values:
        return eval_camera_sets(cfg) or [train_cameras(cfg)]
    out: list[tuple[str, ...]] = []
    for v in values:
        if v.strip() in ("all", "each", "subsets"):
            ev = replace(cfg.evaluator, camera_sets=(v.strip(),))
            new = eval_camera_sets(replace(cfg, evaluator=ev))
        else:
            new = [check_cameras(v, cfg)]
        out.extend(c for c in new if c not in out)
    return out


def live_table(progress: list[SetProgress]) -> Table:
    """The offline evaluation so far: a row per camera set (episodes done, success, return)."""
    table = Table(title="offline evaluation")
    for col in ("camera set", "episodes", "success", "any-step success", "return", "time"):
        table.add_column(col)

    def cell(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    for p in progress:
        table.add_row(
            p.camera_set,
            f"{p.done}/{p.episodes}",
            cell(p.success_rate),
            cell(p.any_success_rate),
            cell(p.mean_return),
            f"{p.wall_s:.0f} s" if p.started is not None else "waiting",
        )
    return table


def progress_lines() -> Callable[[list[SetProgress]], None]:
    """An `on_progress` that prints one line per camera set once its episodes are done."""
    said: set[str] = set()

    def show(progress: list[SetProgress]) -> None:
        for p in progress:
            if p.done == p.episodes and p.camera_set not in said:
                said.add(p.camera_set)
                err.print(
                    f"{p.camera_set}: {p.done} episodes, success {p.success_rate:.2f}, return "
                    f"{p.mean_return:.2f} ({p.wall_s:.0f} s)",
                    markup=False,
                )

    return show


def _evaluate_offline(
    source: Path,
    cameras: list[str] | None,
    episodes: int | None,
    seed: int | None,
    fail: str | None,
    csv: Path | None,
    last: bool,
    *,
    follow: bool,
    sampled: bool = False,
) -> None:
    if follow:
        raise ConfigError("--follow is invalid with --checkpoint: allowed only for a live run")
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed={seed} is invalid: allowed an integer >= 0")
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--eval-episodes={episodes} is invalid: allowed an integer >= 1")
    loaded = load_source(source, "--checkpoint", best=not last)
    sets = _camera_sets(cameras, loaded.cfg)
    schedule = offline_fail(fail, loaded.cfg)
    if schedule:
        o.check_fail_leaves_camera(schedule, *sets)
    from actors.offline import evaluate_offline, offline_cost, run_folder_of
    from deploy.cost import wall_time

    folder = run_folder_of(loaded) or (source if source.is_dir() else source.parent)
    out = csv or folder / "eval-offline.csv"
    n = episodes or loaded.cfg.evaluator.eval_episodes
    steps = task_spec(loaded.cfg.env.task).episode_steps
    cost = offline_cost(loaded, sets, n, fail_schedule=schedule)
    err.print(
        f"evaluating {describe(loaded)}: {len(sets)} camera set(s) x {n} episodes of up to "
        f"{steps} env steps ({len(sets) * n * steps:,} env steps, {cost.images:,} camera "
        f"images); up to {wall_time(cost.seconds)} on this machine ({cost.image_s * 1000:.0f} "
        f"ms per camera image with its step and decision, timed on {cost.probed} decisions "
        "just now)",
        markup=False,
    )
    run = functools.partial(
        evaluate_offline,
        loaded,
        sets,
        episodes=n,  # the count said above
        seed=seed,
        fail_schedule=schedule,
        deterministic=not sampled,
    )
    if err.is_terminal:  # the table fills in as episodes end
        with Live(live_table([]), console=err, transient=True, refresh_per_second=4) as live:
            results = run(csv=out, on_progress=lambda ps: live.update(live_table(ps)))
    else:  # a log: a line per camera set as it ends
        results = run(csv=out, on_progress=progress_lines())
    actions = "sampled actions" if sampled else "deterministic actions"
    table = Table(
        title=f"{loaded.cfg.run_id}: offline evaluation, policy v{loaded.version}, {actions}"
    )
    for col in ("camera set", "episodes", "success", "any-step success", "return", "failing"):
        table.add_column(col)
    for r in results:
        table.add_row(
            r.camera_set,
            str(r.episodes),
            f"{r.success_rate:.2f}",
            f"{r.any_success_rate:.2f}",
            f"{r.mean_return:.2f} ± {r.std_return:.2f}",
            r.fail_schedule or "-",
        )
    Console(width=120).print(table)
    print(f"wrote {out}")
