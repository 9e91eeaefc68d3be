"""What the command modules share: one-line usage errors (exit 2), the stderr console, the
options several commands take, opening a role's session from a command."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console

from deploy import options as o
from mvd.config import ConfigError, RunConfig, train_cameras
from mvd.envs.specs import task_spec
from mvd.suggest import did_you_mean

if TYPE_CHECKING:
    from protocol.keys import Role

F = TypeVar("F", bound=Callable[..., Any])


err = Console(stderr=True, highlight=False, soft_wrap=True)


def say(line: str) -> None:
    """One plain line on stderr (no markup)."""
    err.print(line, markup=False)


def usage_error_types() -> tuple[type[ValueError], ...]:
    """Config errors, and network settings that cannot work (`protocol.session`, imported only
    by the commands that open a session: the CLI starts without Zenoh)."""
    session = sys.modules.get("protocol.session")
    return (ConfigError, session.SessionConfigError) if session else (ConfigError,)


def usage_errors(fn: F) -> F:
    """Turn config validation errors into one line on stderr and exit status 2."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except ValueError as e:
            if not isinstance(e, usage_error_types()):
                raise
            err.print(f"error: {o.name_options(str(e))}", markup=False)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


JoinPresetOpt = Annotated[
    str | None,
    typer.Option(
        "--preset",
        help="Only for a run on another host whose learner does not serve its config (an "
        "older version): its task preset. A run found under --runs-dir is joined with its own "
        "saved config and endpoints; with --connect and no run folder here, with the config "
        "its learner serves (refused where --preset contradicts it).",
        show_default=False,
    ),
]


def resolve(
    preset_name: str, config_file: Path | None, sets: list[str] | None, **kw: Any
) -> RunConfig:
    return o.build_config(preset_name, config_file, sets, **kw)


SourceHelp = (
    "A run folder (its best policy, checkpoints/best-policy.safetensors, when it has one; else "
    "its newest readable checkpoint), a checkpoint file (learner-*.pt), a best-policy file or "
    "a folder written by `mvd-cluster export`."
)


LastOpt = Annotated[
    bool,
    typer.Option("--last", help="From a run folder: its newest checkpoint, not its best policy."),
]


def check_live(cfg: RunConfig, connect: str | None) -> None:
    """A run joined by name whose folder is here but that no live supervisor holds is not
    running: say so at once (exit 1) instead of waiting for its learner."""
    from deploy.runs import folder_of, is_live

    folder = folder_of(cfg.runs_dir, cfg.run_id)
    if connect is None and (folder / "config.json").is_file() and not is_live(folder):
        err.print(
            f"error: run {cfg.run_id} is not running (no live supervisor or learner holds "
            f"its lock in {folder}); see mvd-cluster status --run {cfg.run_id} "
            f"--runs-dir {cfg.runs_dir}, or resume it with mvd-cluster up --run {cfg.run_id} "
            f"--runs-dir {cfg.runs_dir}",
            markup=False,
        )
        raise typer.Exit(1)


def check_cameras(cameras: str | None, cfg: RunConfig) -> tuple[str, ...]:
    """--cameras of `evaluate`: a subset of the training cameras (default all), put in the run's
    camera order so that the set has the name `up --evaluators subsets` gives it."""
    from actors.evaluator import camera_subset

    known = train_cameras(cfg)
    if cameras is None:
        return known
    names = o.one_camera_set(cameras)
    try:
        return camera_subset(names, known)
    except ValueError:
        raise ConfigError(
            f"--cameras={cameras!r} is invalid{did_you_mean(names, known)}: allowed one camera "
            f"set, cameras of {'+'.join(known)} joined by '+'"
        ) from None


def check_onlookers(
    onlookers: str | None, cfg: RunConfig, cameras: tuple[str, ...]
) -> tuple[str, ...]:
    """--onlooker of `video`: cameras of the run's task other than `cameras`, in task order."""
    from actors.evaluator import onlooker_subset

    if onlookers is None:
        return ()
    task_cams = task_spec(cfg.env.task).cameras
    allowed = [c for c in task_cams if c not in cameras]
    names = o.one_camera_set(onlookers)
    try:
        return onlooker_subset(names, task_cams, cameras)
    except ValueError:
        raise ConfigError(
            f"--onlooker={onlookers!r} is invalid"
            f"{did_you_mean([n for n in names if n not in task_cams], allowed)}: allowed "
            + (
                f"cameras of {'+'.join(allowed)} (the task's not in --cameras), joined by '+'"
                if allowed
                else f"none: the policy acts on every camera of {cfg.env.task}"
            )
        ) from None


def _joining_access(cfg: RunConfig, role: str) -> Any:
    """A joining process authenticates with the run's credentials where it has them (learner
    and actor commands started by hand take MVD_ACCESS_DIR, see protocol.session)."""
    from deploy.runs import access_of, folder_of

    if role in ("evaluator", "policy_server"):
        return access_of(folder_of(cfg.runs_dir, cfg.run_id))
    return None


def _cannot_open(cfg: RunConfig, role: str, e: RuntimeError) -> NoReturn:
    """'Cannot open' (nothing answers at the endpoints after the wait, a busy port, credentials
    refused) is one line on stderr and exit 1."""
    from deploy.runs import client_endpoints, connection_error

    eps = cfg.network.listen if role == "learner" else client_endpoints(cfg)
    err.print(f"error: {connection_error(e, eps, cfg.run_id)}", markup=False)
    raise typer.Exit(1) from None


def run_role_command(cfg: RunConfig, role: Role, log_name: str, body: Any) -> Any:
    """A role command (`learner`, `actor`, `evaluate` joining a run): `deploy.roles.run_role`,
    as the processes `up` spawns, with a session that cannot open as one line and exit 1."""
    from deploy.roles import run_role
    from protocol.access import PER_PROCESS_ROLES

    pid = log_name if role in PER_PROCESS_ROLES else None  # an actor authenticates as itself
    return run_role(
        cfg,
        role,
        log_name,
        body,
        access=_joining_access(cfg, role),
        process_id=pid,
        on_open_error=lambda e: _cannot_open(cfg, role, e),
    )


def open_role_transport(cfg: RunConfig, role: Role) -> Any:
    """`open_transport` for a command that holds the session itself (`serve --follow`), with
    the errors of `run_role_command`."""
    from protocol.session import open_transport

    try:
        return open_transport(cfg.network, role, access=_joining_access(cfg, role))
    except RuntimeError as e:
        _cannot_open(cfg, role, e)


def load_source(source: Path, name: str, *, best: bool) -> Any:
    """`actors.policy_server.load_policy`; a path without a policy is a usage error naming
    `name` (the argument or option)."""
    from actors.policy_server import LoadError, load_policy

    if not source.exists():
        raise ConfigError(f"{name}={str(source)!r} is invalid: no such file or folder")
    try:
        return load_policy(source, best=best)
    except LoadError as e:
        raise ConfigError(f"{name}={str(source)!r} is invalid: {e}") from None


def describe(loaded: Any) -> str:
    p = loaded.provenance
    what = "best policy" if p is not None and p.source == "best" else "policy"
    at = f" at {p.env_steps:,} env steps" if p is not None else ""
    return f"{what} v{loaded.version}{at} of run {loaded.cfg.run_id} ({loaded.path})"


def offline_fail(fail: str | None, cfg: RunConfig) -> str | None:
    if fail is None:
        return None
    from mvd.failures import check_schedule_cameras, parse_schedule

    try:
        check_schedule_cameras(parse_schedule(fail), train_cameras(cfg))
    except ValueError as e:
        raise ConfigError(f"--fail={fail!r} is invalid: {e}") from None
    return fail
