"""`mvd-cluster`: the command line. Every option maps onto a config field (deploy/options.py).

Bad values exit with status 2 and one line naming the option or field and what is allowed.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from deploy import options as o
from mvd.config import PRESETS, ConfigError, RunConfig, preset, train_cameras

F = TypeVar("F", bound=Callable[..., Any])
err = Console(stderr=True, highlight=False, soft_wrap=True)


class _OneLineErrors(typer.Typer):
    """A Typer app whose usage errors are one line on stderr (exit 2), never a box or traceback."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from typer._click import exceptions as click_exc

        kwargs["standalone_mode"] = False
        try:
            rv = super().__call__(*args, **kwargs)
        except click_exc.ClickException as e:
            ctx = getattr(e, "ctx", None)
            where = f"{ctx.command_path}: " if ctx is not None else ""
            err.print(f"error: {where}{e.format_message()}", markup=False)
            sys.exit(e.exit_code)
        except typer.Abort:
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


app = _OneLineErrors(
    name="mvd-cluster",
    help="Distributed multi-view disentanglement (MVD) RL over Eclipse Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
envs_app = typer.Typer(help="Look at the multi-camera simulators.", no_args_is_help=True)
app.add_typer(envs_app, name="envs")


def usage_errors(fn: F) -> F:
    """Turn config validation errors into one line on stderr and exit status 2."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except ConfigError as e:
            err.print(f"error: {o.name_options(str(e))}", markup=False)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def not_implemented(command: str, issue: int) -> None:
    err.print(f"mvd-cluster {command}: not implemented yet (tracked in issue {issue})")
    raise typer.Exit(1)


@app.command()
def presets() -> None:
    """List the task presets with their key values."""
    table = Table(title="mvd-cluster presets (the paper's hyperparameter table)")
    for col in ("preset", "cameras", "frame stack", "action repeat", "steps", "algorithm", "eval"):
        table.add_column(col)
    for name in PRESETS:
        cfg = preset(name)
        table.add_row(
            name,
            ", ".join(train_cameras(cfg)),
            str(cfg.env.frame_stack),
            str(cfg.env.action_repeat),
            f"{cfg.total_steps:,}",
            f"{cfg.agent.base} + {cfg.agent.method}",
            f"every {cfg.evaluator.eval_every:,}, {cfg.evaluator.eval_episodes} ep",
        )
    console = Console()
    if not console.is_terminal:
        console = Console(width=160)
    console.print(table)


@app.command()
@usage_errors
def config(
    preset_name: o.PresetOpt = "panda-reach",
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
    out: Annotated[Path | None, typer.Option(help="Write the resolved config here.")] = None,
) -> None:
    """Print (or save) the resolved config of a preset with overrides, as JSON."""
    import json

    from mvd.config import save_config

    cfg = o.build_config(preset_name, config_file, sets)
    if out:
        save_config(cfg, out)
    print(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))


def _resolve(
    preset_name: str, config_file: Path | None, sets: list[str] | None, **kw: Any
) -> RunConfig:
    return o.build_config(preset_name, config_file, sets, **kw)


@app.command()
@usage_errors
def up(
    actors: o.ActorsOpt = None,
    evaluators: o.EvaluatorsOpt = None,
    preset_name: o.PresetOpt = "panda-reach",
    steps: o.StepsOpt = None,
    run: o.RunOpt = None,
    seed: o.SeedOpt = None,
    method: o.MethodOpt = None,
    base: o.BaseOpt = None,
    cameras: o.CamerasOpt = None,
    device: o.DeviceOpt = None,
    precision: o.PrecisionOpt = None,
    init_steps: o.InitStepsOpt = None,
    utd: o.UtdOpt = None,
    eval_every: o.EvalEveryOpt = None,
    eval_episodes: o.EvalEpisodesOpt = None,
    listen: o.ListenOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
    no_live: Annotated[bool, typer.Option("--no-live", help="No live table (logs only).")] = False,
) -> None:
    """Launch a whole cluster on this machine: learner, N actors, evaluators per camera set."""
    cfg = _resolve(
        preset_name,
        config_file,
        sets,
        actors=actors,
        evaluators=evaluators,
        steps=steps,
        run=run,
        seed=seed,
        method=method,
        base=base,
        cameras=cameras,
        device=device,
        precision=precision,
        init_steps=init_steps,
        utd=utd,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        listen=listen,
        runs_dir=runs_dir,
    )
    from deploy.supervisor import Supervisor

    raise typer.Exit(Supervisor(cfg).run(live=not no_live))


@app.command()
@usage_errors
def learner(
    preset_name: o.PresetOpt = "panda-reach",
    run: o.RunOpt = None,
    listen: o.ListenOpt = None,
    connect: o.ConnectOpt = None,
    mode: o.ModeOpt = None,
    device: o.DeviceOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Run the learner role alone (multi-host use)."""
    cfg = _resolve(
        preset_name,
        config_file,
        sets,
        run=run,
        listen=listen,
        connect=connect,
        mode=mode,
        device=device,
        runs_dir=runs_dir,
    )
    from learner.process import open_transport, setup_logging, stop_on_signals
    from learner.worker import run_learner

    setup_logging("learner")
    transport = open_transport(cfg.network, "learner")
    try:
        run_learner(cfg, transport, stop_on_signals())
    finally:
        transport.close()


@app.command()
@usage_errors
def actor(
    index: Annotated[int, typer.Option(help="Actor index (seeds the env: seed + 1000*(k+1)).")] = 0,
    preset_name: o.PresetOpt = "panda-reach",
    run: o.RunOpt = None,
    connect: o.ConnectOpt = None,
    mode: o.ModeOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Run one actor role alone (multi-host use)."""
    cfg = _resolve(
        preset_name, config_file, sets, run=run, connect=connect, mode=mode, runs_dir=runs_dir
    )
    from actors.worker import run_actor
    from learner.process import open_transport, setup_logging, stop_on_signals

    setup_logging(f"actor{index}")
    transport = open_transport(cfg.network, "actor")
    try:
        run_actor(cfg, index, transport, stop_on_signals())
    finally:
        transport.close()


@app.command()
@usage_errors
def evaluate(
    cameras: Annotated[
        str | None, typer.Option(help="Camera subset to evaluate, comma separated (default all).")
    ] = None,
    preset_name: o.PresetOpt = "panda-reach",
    run: o.RunOpt = None,
    connect: o.ConnectOpt = None,
    follow: Annotated[bool, typer.Option(help="Keep evaluating as the run goes on.")] = False,
    eval_episodes: o.EvalEpisodesOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Join a running cluster, fetch the latest weights and evaluate a camera set."""
    cfg = _resolve(
        preset_name,
        config_file,
        sets,
        run=run,
        connect=connect,
        eval_episodes=eval_episodes,
        runs_dir=runs_dir,
    )
    saved = Path(cfg.runs_dir) / cfg.run_id / "config.json"
    if saved.exists() and config_file is None:  # the run's own config (networks, task)
        from mvd.config import apply_overrides, load_config_file

        cfg = apply_overrides(
            RunConfig.from_dict(load_config_file(saved)),
            {k: v for k, v in {"network.connect": connect, "runs_dir": runs_dir,
                               "evaluator.eval_episodes": eval_episodes}.items() if v},
        )  # fmt: skip
    cams = tuple(c for c in (cameras or "").split(",") if c) or train_cameras(cfg)
    from actors.worker import run_evaluator
    from learner.process import open_transport, setup_logging, stop_on_signals

    setup_logging("evaluate")
    transport = open_transport(cfg.network, "evaluator")
    try:
        results = run_evaluator(cfg, cams, transport, stop_on_signals(), follow=follow)
    finally:
        transport.close()
    for r in results:
        print(
            f"{r.camera_set}: env step {r.env_step}, policy {r.policy_version}, "
            f"success {r.success_rate:.2f}, return {r.mean_return:.2f} ({r.episodes} episodes)"
        )
    if not results:
        err.print("no evaluation ran: no weights or progress received from the learner")
        raise typer.Exit(1)


@app.command()
@usage_errors
def serial(
    preset_name: o.PresetOpt = "smoke",
    steps: o.StepsOpt = None,
    run: o.RunOpt = None,
    seed: o.SeedOpt = None,
    method: o.MethodOpt = None,
    base: o.BaseOpt = None,
    cameras: o.CamerasOpt = None,
    evaluators: o.EvaluatorsOpt = None,
    eval_every: o.EvalEveryOpt = None,
    eval_episodes: o.EvalEpisodesOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Train and evaluate in one process, deterministically for a seed (the debugging story)."""
    cfg = _resolve(
        preset_name,
        config_file,
        sets,
        steps=steps,
        run=run,
        seed=seed,
        method=method,
        base=base,
        cameras=cameras,
        evaluators=evaluators,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        runs_dir=runs_dir,
    )
    from deploy.serial import run_serial

    run_serial(cfg)


@app.command()
@usage_errors
def status(
    run: o.RunOpt = None,
    connect: o.ConnectOpt = None,
    preset_name: o.PresetOpt = "panda-reach",
    wait: Annotated[float, typer.Option(help="Seconds to wait for the learner's progress.")] = 5.0,
) -> None:
    """One-shot view of a live run from any shell."""
    from deploy.status import show_status

    cfg = _resolve(preset_name, None, None, run=run, connect=connect)
    if not show_status(cfg, wait_s=wait):
        raise typer.Exit(1)


@app.command()
@usage_errors
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run folders to plot.")],
    out: Annotated[Path, typer.Option(help="Output figure (.png or .pdf).")] = Path("fig.png"),
    metric: Annotated[str, typer.Option(help="success or return.")] = "success",
) -> None:
    """Draw the paper's figure from run folders: success vs env steps per camera set."""
    if metric not in ("success", "return"):
        raise ConfigError(f"--metric={metric!r} is invalid: allowed one of 'success', 'return'")
    not_implemented("plot", 7)


@envs_app.command("show")
@usage_errors
def envs_show(
    tasks: Annotated[list[str], typer.Argument(help="Task names (or 'all').")],
    out: Annotated[Path, typer.Option(help="Output PNG.")] = Path("grid.png"),
    steps: Annotated[int, typer.Option(help="Random steps before the picture.")] = 5,
    image_size: Annotated[int, typer.Option(help="Image side in pixels.")] = 84,
    seed: Annotated[int, typer.Option(help="Env seed.")] = 0,
) -> None:
    """Save a picture of every camera of the given tasks after a few random steps."""
    from mvd.envs.specs import TASKS

    names = list(TASKS) if tasks == ["all"] else tasks
    for t in names:
        if t not in TASKS:
            raise ConfigError(f"TASK={t!r} is invalid: allowed one of {', '.join(TASKS)}, all")
    from mvd.envs.show import save_camera_grid

    save_camera_grid(names, out, steps=steps, seed=seed, image_size=image_size)
    print(f"wrote {out}")


if __name__ == "__main__":  # pragma: no cover
    app()
