"""`mvd-cluster`: the command line. Every option maps onto a config field (deploy/options.py).

Bad values exit with status 2 and one line naming the option or field and what is allowed.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from deploy import options as o
from deploy.commands import cluster, evaluate, policies, tools
from deploy.commands.common import err, usage_errors
from mvd.config import PRESETS, preset, train_cameras
from runtime.process import exit_without_final_gc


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


def _flags_without_a_metavar() -> None:
    """typer prints `<bool>` after every flag in --help (`--no-live <bool>`), as if it took a
    value: a flag shows no type."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich

    def display_type_rich(self: TyperOption, ctx: Any) -> str | None:
        return None if self.is_flag else shown(self, ctx)

    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]


_flags_without_a_metavar()

app = _OneLineErrors(
    name="mvd-cluster",
    help="Distributed multi-view disentanglement (MVD) RL over Eclipse Zenoh.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion, --show-completion (bash, zsh, fish)
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},  # -h on every command too
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            print(f"mvd-cluster {version('mvd-cluster')}")
        except PackageNotFoundError:  # run from a source tree that is not installed
            print("mvd-cluster (not installed)")
        raise typer.Exit(0)


@app.callback()
def _main(
    show_version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version,
            is_eager=True,
            help="Print the installed version and exit.",
        ),
    ] = False,
) -> None:
    """Distributed multi-view disentanglement (MVD) RL over Eclipse Zenoh."""


envs_app = typer.Typer(help="Look at the multi-camera simulators.", no_args_is_help=True)
app.add_typer(envs_app, name="envs")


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
    steps: o.StepsOpt = None,
    seed: o.SeedOpt = None,
    method: o.MethodOpt = None,
    base: o.BaseOpt = None,
    cameras: o.CamerasOpt = None,
    device: o.DeviceOpt = None,
    precision: o.PrecisionOpt = None,
    actors: o.ActorsOpt = None,
    init_steps: o.InitStepsOpt = None,
    utd: o.UtdOpt = None,
    evaluators: o.EvaluatorsOpt = None,
    eval_every: o.EvalEveryOpt = None,
    eval_episodes: o.EvalEpisodesOpt = None,
    fail: o.FailOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            help="Write the resolved config here, in the format of its suffix (.toml, .yaml, "
            ".json): `--config` reads it back unchanged."
        ),
    ] = None,
    list_fields: Annotated[
        bool,
        typer.Option(
            "--fields",
            help="List every config field (type, default, docstring) as markdown: docs/config.md.",
        ),
    ] = False,
) -> None:
    """Print (or save) the resolved config: the preset < --config file < each --set < the
    named options (--steps, --cameras, ...), as `up` builds it. --fields lists the fields."""
    import json

    from mvd.config import fields_markdown, write_config_file

    if list_fields:
        print(fields_markdown(), end="")
        return
    cfg = o.build_config(preset_name, config_file, sets, **o.named_options(locals()))
    if out:
        write_config_file(cfg, out)
    print(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))


# The commands, in the order of `mvd-cluster --help`.
for _fn in (
    cluster.up,
    cluster.prepare,
    cluster.learner,
    cluster.actor,
    evaluate.evaluate,
    policies.serve,
    policies.export,
    policies.video,
    cluster.serial,
    cluster.status,
    cluster.router,
    tools.plot,
    policies.saliency,
    tools.sweep,
):
    app.command()(usage_errors(_fn))
envs_app.command("show")(usage_errors(tools.envs_show))


study_app = typer.Typer(
    help="Learning studies (studies/*.toml): advance in time-boxed slices, then report.",
    no_args_is_help=True,
)
app.add_typer(study_app, name="study")
study_app.command("run")(usage_errors(tools.study_run))
study_app.command("report")(usage_errors(tools.study_report))


def _short_helps(*apps: typer.Typer) -> None:
    """The command list shows each command's first paragraph as one line (a docstring wraps
    lines; Typer's list would break them mid-phrase)."""
    for a in apps:
        for info in a.registered_commands:
            text = info.help or (info.callback.__doc__ if info.callback else None) or ""
            first = text.strip().split("\n\n")[0]
            if info.short_help is None and first:
                info.short_help = " ".join(first.split())


_short_helps(app, envs_app, study_app)


def main() -> None:
    """The `mvd-cluster` script."""
    exit_without_final_gc()
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
