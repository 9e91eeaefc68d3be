"""`mvd-cluster`: the command line. Every option maps onto a config field (deploy/options.py).

Bad values exit with status 2 and one line naming the option or field and what is allowed.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from deploy import options as o
from mvd.config import PRESETS, ConfigError, RunConfig, camera_set_name, preset, train_cameras

F = TypeVar("F", bound=Callable[..., Any])
err = Console(stderr=True, highlight=False, soft_wrap=True)


def _say(line: str) -> None:
    """One plain line on stderr (no markup)."""
    err.print(line, markup=False)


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


def _usage_error_types() -> tuple[type[ValueError], ...]:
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
            if not isinstance(e, _usage_error_types()):
                raise
            err.print(f"error: {o.name_options(str(e))}", markup=False)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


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


def _resolve(
    preset_name: str, config_file: Path | None, sets: list[str] | None, **kw: Any
) -> RunConfig:
    return o.build_config(preset_name, config_file, sets, **kw)


@app.command()
@usage_errors
def up(
    actors: o.ActorsOpt = None,
    evaluators: o.EvaluatorsOpt = None,
    preset_name: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="Task preset of a new run (default panda-reach). An existing run (--run) resumes "
            "with its saved config: a --preset that contradicts it is refused.",
        ),
    ] = None,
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
    fail: o.FailOpt = None,
    listen: o.ListenOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
    no_live: Annotated[
        bool,
        typer.Option(
            "--no-live",
            help="No live table: one progress line every --log-every seconds (as when the "
            "output is not a terminal).",
        ),
    ] = False,
    log_every: Annotated[
        float, typer.Option(help="Seconds between progress lines without a live table.")
    ] = 10.0,
    new: Annotated[
        bool,
        typer.Option(
            "--new",
            help="Start the run over: an existing run folder of this name is moved to "
            "<runs-dir>/replaced/<run>-<time>/ first; its saved config is used unless --preset "
            "is given.",
        ),
    ] = False,
    fresh: Annotated[
        bool,
        typer.Option(
            "--fresh",
            help="Start the run over from step 0 when it has checkpoints but none of them reads "
            "(without it the learner refuses and the run stops; unreadable checkpoints are kept "
            "as *.corrupt).",
        ),
    ] = False,
) -> None:
    """Launch a whole cluster on this machine: learner, N actors, evaluators per camera set.

    With no --listen the learner takes a free port, written to runs/<run>/endpoints.json (every
    command that joins the run by name reads it), so any number of runs share a machine.
    `--run NAME` on an existing run resumes it from its last checkpoint (counters, policy
    version, optimiser state, replay) with its saved config; options that would change what it
    learns (task, cameras, method, agent, seed) are refused; pass a larger --steps to train a
    finished run on, or --new to start over."""
    if not log_every > 0:
        raise ConfigError(f"--log-every={log_every!r} is invalid: allowed a number > 0")
    from deploy import runs as r

    if run is None:
        run = f"{preset_name or 'panda-reach'}-{time.strftime('%Y%m%d-%H%M%S')}"
    named = dict(
        actors=actors, evaluators=evaluators, steps=steps, run=run, seed=seed, method=method,
        base=base, cameras=cameras, device=device, precision=precision, init_steps=init_steps,
        utd=utd, eval_every=eval_every, eval_episodes=eval_episodes, fail=fail, listen=listen,
        runs_dir=runs_dir,
    )  # fmt: skip
    if not r.listen_given(listen, sets, config_file):
        named["listen"] = r.free_listen()
    folder = r.folder_of(runs_dir or "runs", run)
    try:
        r.check_not_live(folder, run)  # nothing is created before the config is valid
        if new and r.exists(folder):
            saved = folder / "config.json"
            if preset_name is None and saved.is_file():  # the same experiment, from step 0
                from mvd.config import load_config_file

                base = "its saved config"
                cfg = o.build_config("smoke", config_file, sets, saved=load_config_file(saved),
                                     **named)  # fmt: skip
            else:
                base = f"preset {preset_name or 'panda-reach'}"
                cfg = o.build_config(preset_name or "panda-reach", config_file, sets, **named)
            o.check_up(cfg)
            aside = r.replace_aside(folder)
            err.print(f"--new: moved the old run {run} to {aside}; starting it over from {base}",
                      markup=False)  # fmt: skip
        else:
            cfg = r.up_config(folder, preset_name, config_file, sets, named, say=_say)
        from deploy.supervisor import Supervisor

        with r.hold(folder, run):
            code = Supervisor(cfg, fresh=fresh).run(live=not no_live, log_every_s=log_every)
    except r.RunBusyError as e:
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(2) from None
    raise typer.Exit(code)


@app.command()
@usage_errors
def learner(
    preset_name: o.PresetOpt = "panda-reach",
    run: o.RunOpt = None,
    listen: o.ListenOpt = None,
    connect: o.ConnectOpt = None,
    mode: Annotated[
        str | None,
        typer.Option(help=o.doc("network.learner_mode") + " (network.learner_mode)"),
    ] = None,
    device: o.DeviceOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Run the learner role alone (multi-host use: deploy/README.md)."""
    cfg = _resolve(
        preset_name,
        config_file,
        [*(sets or []), *([f"network.learner_mode={mode}"] if mode is not None else [])],
        run=run,
        listen=listen,
        connect=connect,
        device=device,
        runs_dir=runs_dir,
    )
    from learner.worker import run_learner
    from mvd.process import setup_logging, stop_on_signals

    setup_logging("learner")
    transport = _open_role_transport(cfg, "learner")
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
    from mvd.process import setup_logging, stop_on_signals

    setup_logging(f"actor{index}")
    transport = _open_role_transport(cfg, "actor")
    try:
        run_actor(cfg, index, transport, stop_on_signals())
    finally:
        transport.close()


SourceHelp = (
    "A run folder (its best policy, checkpoints/best-policy.safetensors, when it has one; else "
    "its newest readable checkpoint), a checkpoint file (learner-*.pt), a best-policy file or "
    "a folder written by `mvd-cluster export`."
)
LastOpt = Annotated[
    bool,
    typer.Option("--last", help="From a run folder: its newest checkpoint, not its best policy."),
]


@app.command()
@usage_errors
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
            help="Camera subset to evaluate, comma separated (default all). With --checkpoint: "
            "repeatable, and 'all', 'each', 'subsets' too (default the run's "
            "evaluator.camera_sets).",
            show_default=False,
        ),
    ] = None,
    preset_name: JoinPresetOpt = None,
    run: o.RunOpt = None,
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
        _evaluate_offline(checkpoint, cameras, episodes or eval_episodes, seed, fail, csv, last,
                          follow=follow)  # fmt: skip
        return
    if cameras is not None and len(cameras) > 1:
        raise ConfigError(
            f"--cameras={cameras!r} is invalid: allowed one camera subset when joining a live "
            "run (several with --checkpoint)"
        )
    eval_episodes = episodes or eval_episodes
    from deploy.runs import join_config

    cfg = join_config(runs_dir, run, preset_name, config_file, sets, connect=connect,
                      role="evaluator", eval_episodes=eval_episodes, fail=fail)  # fmt: skip
    cams = _check_cameras(cameras[0] if cameras else None, cfg)
    o.check_fail_schedule(cfg)
    o.check_fail_leaves_camera(cfg.evaluator.fail_schedule, cams)
    _check_live(cfg, connect)
    from actors.worker import run_evaluator
    from mvd.process import setup_logging, stop_on_signals

    setup_logging("evaluate")
    transport = _open_role_transport(cfg, "evaluator")
    try:
        # A joined evaluator has an id of its own: its rows never pass for (or overwrite)
        # those of the run's evaluator of the same camera set.
        name = f"eval-{camera_set_name(cams, train_cameras(cfg))}-joined{os.getpid()}"
        results = run_evaluator(cfg, cams, transport, stop_on_signals(), follow=follow, name=name)
    finally:
        transport.close()
    for r in results:
        print(
            f"{r.camera_set}: env step {r.env_step}, policy {r.policy_version}, "
            f"success {r.success_rate:.2f}, return {r.mean_return:.2f} ({r.episodes} episodes)"
            + (f", cameras failing: {r.fail_schedule}" if r.fail_schedule else "")
        )
    if not results:
        err.print("no evaluation ran: no weights or progress received from the learner")
        raise typer.Exit(1)


def _check_live(cfg: RunConfig, connect: str | None) -> None:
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


def _load_source(source: Path, name: str, *, best: bool) -> Any:
    """`actors.policy_server.load_policy`; a path without a policy is a usage error naming
    `name` (the argument or option)."""
    from actors.policy_server import LoadError, load_policy

    if not source.exists():
        raise ConfigError(f"{name}={str(source)!r} is invalid: no such file or folder")
    try:
        return load_policy(source, best=best)
    except LoadError as e:
        raise ConfigError(f"{name}={str(source)!r} is invalid: {e}") from None


def _describe(loaded: Any) -> str:
    p = loaded.provenance
    what = "best policy" if p is not None and p.source == "best" else "policy"
    at = f" at {p.env_steps:,} env steps" if p is not None else ""
    return f"{what} v{loaded.version}{at} of run {loaded.cfg.run_id} ({loaded.path})"


def _offline_fail(fail: str | None, cfg: RunConfig) -> str | None:
    if fail is None:
        return None
    from mvd.failures import check_schedule_cameras, parse_schedule

    try:
        check_schedule_cameras(parse_schedule(fail), train_cameras(cfg))
    except ValueError as e:
        raise ConfigError(f"--fail={fail!r} is invalid: {e}") from None
    return fail


def _camera_sets(values: list[str] | None, cfg: RunConfig) -> list[tuple[str, ...]]:
    """--cameras of offline evaluation: camera subsets or 'all' / 'each' / 'subsets'."""
    from mvd.config import eval_camera_sets, replace

    if not values:
        return eval_camera_sets(cfg) or [train_cameras(cfg)]
    out: list[tuple[str, ...]] = []
    for v in values:
        if v.strip() in ("all", "each", "subsets"):
            ev = replace(cfg.evaluator, camera_sets=(v.strip(),))
            new = eval_camera_sets(replace(cfg, evaluator=ev))
        else:
            new = [_check_cameras(v, cfg)]
        out.extend(c for c in new if c not in out)
    return out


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
) -> None:
    if follow:
        raise ConfigError("--follow is invalid with --checkpoint: allowed only for a live run")
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed={seed} is invalid: allowed an integer >= 0")
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--eval-episodes={episodes} is invalid: allowed an integer >= 1")
    loaded = _load_source(source, "--checkpoint", best=not last)
    sets = _camera_sets(cameras, loaded.cfg)
    schedule = _offline_fail(fail, loaded.cfg)
    if schedule:
        o.check_fail_leaves_camera(schedule, *sets)
    from actors.offline import evaluate_offline, run_folder_of

    folder = run_folder_of(loaded) or (source if source.is_dir() else source.parent)
    out = csv or folder / "eval-offline.csv"
    err.print(f"evaluating {_describe(loaded)}", markup=False)
    results = evaluate_offline(
        loaded, sets, episodes=episodes, seed=seed, fail_schedule=schedule, csv=out
    )
    table = Table(title=f"{loaded.cfg.run_id}: offline evaluation, policy v{loaded.version}")
    for col in ("camera set", "episodes", "success", "any-step success", "return", "failing"):
        table.add_column(col)
    for r in results:
        table.add_row(
            r.camera_set, str(r.episodes), f"{r.success_rate:.2f}", f"{r.any_success_rate:.2f}",
            f"{r.mean_return:.2f} ± {r.std_return:.2f}", r.fail_schedule or "-",
        )  # fmt: skip
    Console(width=120).print(table)
    print(f"wrote {out}")


def _check_cameras(cameras: str | None, cfg: RunConfig) -> tuple[str, ...]:
    """--cameras of `evaluate`: a subset of the training cameras (default all), put in the run's
    camera order so that the set has the name `up --evaluators subsets` gives it."""
    from actors.evaluator import camera_subset

    known = train_cameras(cfg)
    if cameras is None:
        return known
    try:
        return camera_subset(tuple(c.strip() for c in cameras.split(",") if c.strip()), known)
    except ValueError:
        raise ConfigError(
            f"--cameras={cameras!r} is invalid: allowed a comma-separated subset of "
            + ",".join(known)
        ) from None


@app.command()
@usage_errors
def serve(
    checkpoint: Annotated[
        Path | None,
        typer.Argument(
            help="A checkpoint file (runs/RUN/checkpoints/learner-*.pt), a run folder (its "
            "newest readable checkpoint), a best-policy file or a folder written by "
            "`mvd-cluster export`. With --follow: the policy to serve until the run's weights "
            "arrive (default the run folder's newest checkpoint, else version 0).",
            show_default=False,
        ),
    ] = None,
    listen: Annotated[
        str, typer.Option(help="Zenoh endpoint to listen on (robots connect here).")
    ] = "tcp/127.0.0.1:7448",
    run: Annotated[
        str | None,
        typer.Option(
            help="Run id of the key mvd/RUN/policy/act (default: the checkpoint's).",
            show_default=False,
        ),
    ] = None,
    mode: Annotated[
        str, typer.Option(help="Zenoh mode of the server's session: router or peer.")
    ] = "router",
    connect: Annotated[
        str | None,
        typer.Option(
            help="Also connect to these Zenoh endpoints (comma separated; a router). With "
            "--follow: the live run's endpoints instead (default its config's network.connect, "
            "else network.listen: the learner).",
            show_default=False,
        ),
    ] = None,
    follow: Annotated[
        str | None,
        typer.Option(
            help="Follow a live run (a run folder, or a run id under --runs-dir): subscribe to "
            "its weights and swap them in between requests; replies carry the version.",
            show_default=False,
        ),
    ] = None,
    runs_dir: o.RunsDirOpt = None,
    threads: Annotated[int, typer.Option(help="torch threads for acting.")] = 1,
) -> None:
    """Serve a trained policy: robots send the frames of the cameras they have (any subset)
    and get the deterministic action back (queryable mvd/RUN/policy/act). With --follow, the
    policy of a live run, kept on its newest weights.

    Deterministic requests (the default): the same frames give the same action. With several
    cameras, the pair i, j that builds z is drawn from a generator seeded by a hash of the
    request's frames and proprio, never from state shared between requests. deterministic=False
    requests sample the action, their pair drawn from the policy's generator (run seed)."""
    from protocol.zenoh_transport import ZenohSettings

    if mode not in ("router", "peer"):
        raise ConfigError(f"--mode={mode!r} is invalid: allowed one of 'router', 'peer'")
    if threads < 1:
        raise ConfigError(f"--threads={threads!r} is invalid: allowed an integer >= 1")
    if checkpoint is None and follow is None:
        raise ConfigError(
            "CHECKPOINT is missing: allowed a checkpoint, run folder or exported folder, "
            "or --follow RUN"
        )
    try:
        settings = ZenohSettings(
            mode=mode,  # type: ignore[arg-type]
            listen=(listen,),
            connect=()
            if follow
            else tuple(e.strip() for e in (connect or "").split(",") if e.strip()),
        )
    except ValueError as e:
        raise ConfigError(f"--listen/--connect is invalid: {e}") from None
    from actors.policy_server import (
        PolicyServer,
        WeightsFollower,
        fresh_policy,
        run_policy_server,
        tensor_mismatch,
    )
    from mvd.process import setup_logging, stop_on_signals, torch_threads

    loaded = None if checkpoint is None else _load_source(checkpoint, "CHECKPOINT", best=False)
    follow_cfg = None
    if follow is not None:
        from mvd.config import load_config_file

        folder = Path(follow)
        if not (folder / "config.json").is_file():
            folder = Path(runs_dir or "runs") / follow
        saved = folder / "config.json"
        if saved.is_file():
            from deploy.runs import read_endpoints

            eps = None if connect else read_endpoints(folder)  # the live run's own port
            follow_cfg = o.build_config(
                "smoke", saved=load_config_file(saved),
                connect=connect or (",".join(eps) if eps else None),
            )  # fmt: skip
        elif loaded is not None and loaded.cfg.run_id == follow:  # another host: no run folder
            follow_cfg = o.build_config("smoke", saved=loaded.cfg.to_dict(), connect=connect)
        elif connect is not None:  # another host: the run's learner serves its config
            from deploy.runs import join_config

            follow_cfg = join_config(runs_dir, follow, None, None, None, connect=connect,
                                     role="policy_server")  # fmt: skip
        else:
            raise ConfigError(
                f"--follow={follow!r} is invalid: allowed a run folder or a run id under "
                f"--runs-dir with a config.json (no {saved}), or a run id with --connect (its "
                "learner serves the config)"
            )
        if loaded is None:
            from actors.policy_server import LoadError, load_policy

            try:
                loaded = load_policy(folder)  # its newest checkpoint: a good start
            except LoadError:
                loaded = fresh_policy(follow_cfg)
        mismatch = tensor_mismatch(loaded.policy, follow_cfg)
        if mismatch:
            raise ConfigError(f"CHECKPOINT={str(checkpoint)!r} is invalid: {mismatch}")
    assert loaded is not None
    try:
        server = PolicyServer(
            loaded.policy, run_id=run or loaded.cfg.run_id, version=loaded.version
        )
    except ValueError as e:
        raise ConfigError(f"--run={run!r} is invalid: {e}") from None
    torch_threads(threads)
    setup_logging("policy-server")
    stop = stop_on_signals()
    run_transport = follower = None
    if follow_cfg is not None:  # a client of the run, as an actor (waits for its router)
        run_transport = _open_role_transport(follow_cfg, "policy_server")
        follower = WeightsFollower(server, run_transport, follow_cfg)
    source = f"run {follow_cfg.run_id} (live)" if follow_cfg else str(loaded.path)
    err.print(
        f"serving {source} (run {server.run_id}, policy v{server.version}, cameras "
        f"{','.join(loaded.policy.spec.cameras)}, frames uint8 {loaded.policy.spec.image_shape}) "
        f"on {listen}; Ctrl-C stops",
        markup=False,
    )
    try:
        run_policy_server(server, settings, stop, console=err, follower=follower)
    except RuntimeError as e:  # the listen port is taken, an unreachable router...
        from deploy.runs import one_line

        err.print(
            f"error: {one_line(e)}; check that {listen} is free (--listen) and that "
            f"{', '.join(settings.connect) or 'no --connect'} answers",
            markup=False,
        )
        raise typer.Exit(1) from None
    finally:
        if run_transport is not None:
            run_transport.close()


@app.command()
@usage_errors
def export(
    source: Annotated[Path, typer.Argument(help=SourceHelp, show_default=False)],
    out: Annotated[
        Path,
        typer.Option(
            help="Folder to write policy.safetensors, config.json and README.md into (created; "
            "an existing exported folder is overwritten).",
            show_default=False,
        ),
    ],
    last: LastOpt = False,
    dtype: Annotated[str, typer.Option(help="Weights dtype: float32 or bfloat16.")] = "float32",
) -> None:
    """Export a trained policy (encoders + actor) as safetensors + config.json + a model card,
    loadable anywhere with `from mvd import Policy; Policy.load(OUT)` (no Zenoh)."""
    from mvd.export import DTYPES, is_policy_dir

    if dtype not in DTYPES:
        raise ConfigError(f"--dtype={dtype!r} is invalid: allowed one of {', '.join(DTYPES)}")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not is_policy_dir(out))):
        raise ConfigError(
            f"--out={str(out)!r} is invalid: allowed a new or empty folder, or an exported one"
        )
    from actors.offline import export_policy

    _load_source(source, "SOURCE", best=not last)  # a usage error if there is no policy
    loaded, notes = export_policy(source, out, last=last, dtype=dtype)  # type: ignore[arg-type]
    for note in notes:
        err.print(f"note: {note}", markup=False)
    print(f"exported {_describe(loaded)} to {out} ({dtype})")


@app.command()
@usage_errors
def video(
    source: Annotated[Path, typer.Argument(help=SourceHelp, show_default=False)],
    out: Annotated[Path, typer.Option(help="The MP4 to write.")] = Path("episode.mp4"),
    cameras: Annotated[
        str | None,
        typer.Option(
            help="Cameras the policy acts on, comma separated (default all).", show_default=False
        ),
    ] = None,
    fail: Annotated[
        str | None,
        typer.Option(
            help="Cameras failing during the episode (grammar of evaluator.fail_schedule, e.g. "
            "'cam_a@5-12'); shown grey.",
            show_default=False,
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            help="Env seed of the episode (default the evaluator's first).", show_default=False
        ),
    ] = None,
    last: LastOpt = False,
) -> None:
    """Render one deterministic episode of a trained policy as an MP4: the frames of the cameras
    it acts on side by side (failed ones grey), step, reward and success drawn on."""
    if out.suffix != ".mp4":
        raise ConfigError(f"--out={str(out)!r} is invalid: allowed a file ending .mp4")
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed={seed} is invalid: allowed an integer >= 0")
    loaded = _load_source(source, "SOURCE", best=not last)
    cams = _check_cameras(cameras, loaded.cfg)
    schedule = _offline_fail(fail, loaded.cfg)
    from actors.offline import render_video

    info, r = render_video(loaded, cams, out, seed=seed, fail_schedule=schedule)
    print(
        f"wrote {info.path}: {info.frames} frames {info.size[0]}x{info.size[1]} at {info.fps} "
        f"fps; {_describe(loaded)}, cameras {r.camera_set}: return {r.mean_return:.2f}, "
        f"success {'yes' if r.success_rate else 'no'}"
    )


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
    init_steps: o.InitStepsOpt = None,
    utd: o.UtdOpt = None,
    eval_every: o.EvalEveryOpt = None,
    eval_episodes: o.EvalEpisodesOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
    new: Annotated[
        bool,
        typer.Option(
            "--new",
            help="Start over when the run exists: its folder is moved to "
            "<runs-dir>/replaced/<run>-<time>/ first (serial runs do not resume).",
        ),
    ] = False,
) -> None:
    """Train and evaluate in one process, deterministically for a seed (the debugging story).

    Serial runs do not resume: on an existing run name it refuses (exit 2) unless --new, so that
    one folder never holds two experiments."""
    from deploy import runs as r

    if run is None:
        run = f"serial-{preset_name}-{time.strftime('%Y%m%d-%H%M%S')}"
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
        init_steps=init_steps,
        utd=utd,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        runs_dir=runs_dir,
    )
    from deploy.serial import run_serial

    folder = r.folder_of(cfg.runs_dir, cfg.run_id)
    try:
        r.check_not_live(folder, run)
        if r.exists(folder):
            if not new:
                raise ConfigError(
                    f"--run={run!r} is invalid: run {run} exists in {folder} and serial runs "
                    "do not resume; allowed a new name, or --new to start over (the old "
                    "folder is moved aside)"
                )
            err.print(f"--new: moved the old run {run} to {r.replace_aside(folder)}")
        with r.hold(folder, run):
            run_serial(cfg)
    except r.RunBusyError as e:
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(2) from None


@app.command()
@usage_errors
def status(
    run: o.RunOpt = None,
    connect: o.ConnectOpt = None,
    preset_name: JoinPresetOpt = None,
    wait: Annotated[float, typer.Option(help="Seconds to wait for the learner's progress.")] = 5.0,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """One-shot view of a run: live (its endpoints from runs/<run>/endpoints.json), or what its
    folder says when it is not running; from another host: --connect (the run's config comes
    from its learner; --set network.config_file=deploy/zenoh/client-tls.json5 behind a TLS
    router)."""
    from deploy.runs import folder_of, is_live
    from deploy.status import show_finished, show_status

    if run is None:
        raise ConfigError("--run is missing: allowed the name of a run (a folder under --runs-dir)")
    from deploy.runs import join_config

    cfg = join_config(runs_dir, run, preset_name, config_file, sets, connect=connect,
                      role="status")  # fmt: skip
    folder = folder_of(runs_dir or "runs", run)
    if connect is None and (folder / "config.json").is_file() and not is_live(folder):
        show_finished(cfg, folder)  # no live supervisor holds the run: say what it left
        return
    try:
        ok = show_status(cfg, wait_s=wait)
    except RuntimeError as e:  # nothing answers at the endpoints, or credentials refused
        from deploy.runs import client_endpoints, connection_error

        err.print(f"error: {connection_error(e, client_endpoints(cfg), run)}", markup=False)
        raise typer.Exit(1) from None
    if not ok:
        raise typer.Exit(1)


@app.command()
@usage_errors
def router(
    listen: Annotated[
        str | None,
        typer.Option(
            help="Endpoints to listen on, comma separated (replace the --config file's; "
            "default: the file's, else tcp/127.0.0.1:7447). tcp/0.0.0.0:7447: every interface.",
            show_default=False,
        ),
    ] = None,
    connect: Annotated[
        str | None,
        typer.Option(help="Other routers to connect to, comma separated.", show_default=False),
    ] = None,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="A Zenoh json5 router config: TLS, passwords (deploy/zenoh/router-tls.json5, "
            "router-auth.json5, ...). Scouting is forced off.",
            show_default=False,
        ),
    ] = None,
    interval: Annotated[float, typer.Option(help="Seconds between status lines.")] = 10.0,
    run: Annotated[
        str | None,
        typer.Option(
            help="Also connect to this run's learner (its runs/RUN/endpoints.json): a run that "
            "`up` started on loopback, opened to other hosts by this router's --listen.",
            show_default=False,
        ),
    ] = None,
    runs_dir: o.RunsDirOpt = None,
) -> None:
    """Run a Zenoh router in this process: the hub of a multi-host cluster (deploy/README.md).
    The learner (--mode client), actors, evaluators and status connect to it; with --run it
    bridges to a running run's learner instead. Ctrl-C stops."""
    from deploy.router import router_settings, run_router, split_endpoints
    from mvd.process import setup_logging, stop_on_signals

    if not interval > 0:
        raise ConfigError(f"--interval={interval!r} is invalid: allowed a number > 0")
    peers = split_endpoints(connect)
    if run is not None:
        from deploy.runs import folder_of, read_endpoints

        eps = read_endpoints(folder_of(runs_dir or "runs", run))
        if eps is None:
            raise ConfigError(
                f"--run={run!r} is invalid: {folder_of(runs_dir or 'runs', run)}/endpoints.json "
                "is missing (a run `up` started here writes it; pass --runs-dir to find it)"
            )
        peers = (*peers, *eps)
    settings = router_settings(split_endpoints(listen), peers, zenoh_config)
    setup_logging("router")
    stop = stop_on_signals()
    try:
        console = Console(highlight=False, soft_wrap=True)
        run_router(settings, stop, console=console, interval_s=interval)
    except RuntimeError as e:  # the port is taken, a certificate cannot be read...
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(1) from None


def _open_role_transport(cfg: RunConfig, role: Any) -> Any:
    """`open_transport` for a role command; 'cannot open' (nothing answers at the endpoints
    after the wait, a busy port, credentials refused) is one line on stderr and exit 1."""
    from deploy.runs import access_of, client_endpoints, connection_error, folder_of
    from protocol.session import open_transport

    # A joining process authenticates with the run's credentials where it has them (learner
    # and actor commands started by hand take MVD_ACCESS_DIR, see protocol.session).
    joining = role in ("evaluator", "policy_server")
    access = access_of(folder_of(cfg.runs_dir, cfg.run_id)) if joining else None
    try:
        return open_transport(cfg.network, role, access=access)
    except RuntimeError as e:
        eps = cfg.network.listen if role == "learner" else client_endpoints(cfg)
        err.print(f"error: {connection_error(e, eps, cfg.run_id)}", markup=False)
        raise typer.Exit(1) from None


@app.command()
@usage_errors
def plot(
    run_dirs: Annotated[
        list[Path], typer.Argument(help="Run folders to plot (a folder of runs is expanded).")
    ],
    out: Annotated[
        Path, typer.Option(help="Output figure: .png, .svg, or .pdf (a .png is written beside it).")
    ] = Path("fig.png"),
    metric: Annotated[
        str, typer.Option(help="'success' (final-step success rate) or 'return' (mean return).")
    ] = "success",
    by_failure: Annotated[
        bool,
        typer.Option(
            "--by-failure", help="Success vs camera-failure step (eval rows with a fail_schedule)."
        ),
    ] = False,
) -> None:
    """Draw the paper's figure from run folders: success vs env steps per camera set.

    One row per task; columns 'all cameras' | each camera | other camera sets; one line per
    method (mean ± std over seeds, evaluations binned to evaluator.eval_every).
    """
    if metric not in ("success", "return"):
        raise ConfigError(f"--metric={metric!r} is invalid: allowed one of 'success', 'return'")
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise ConfigError(f"--out={str(out)!r} is invalid: allowed a file ending .png, .pdf, .svg")
    for d in run_dirs:
        if not d.is_dir():
            raise ConfigError(f"RUN_DIRS={str(d)!r} is invalid: allowed existing folders")
    from mvd.analysis.plot import plot_runs

    try:
        data, paths = plot_runs(run_dirs, out, metric=metric, by_failure=by_failure)  # type: ignore[arg-type]
    except ValueError as e:
        err.print(f"mvd-cluster plot: {e}", markup=False)
        raise typer.Exit(1) from None
    for note in data.notes:
        err.print(f"warning: {note}", markup=False)
    for (task, column, label), c in sorted(data.curves.items()):
        print(
            f"{task} | {column} | {label}: {len(c.seeds)} seed(s), {len(c.steps)} points, "
            f"last {c.mean[-1]:.3g} ± {c.std[-1]:.2g} at {c.steps[-1]}"
        )
    print(f"wrote {', '.join(map(str, paths))}")


@app.command()
@usage_errors
def saliency(
    checkpoint: Annotated[
        Path,
        typer.Argument(
            help="A learner checkpoint (runs/<run>/checkpoints/learner-*.pt), or a run folder "
            "(its newest checkpoint)."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Output figure: .png, .pdf or .svg.")] = Path(
        "saliency.png"
    ),
    steps: Annotated[int, typer.Option(help="Random env steps before the observation.")] = 5,
    seed: Annotated[int, typer.Option(help="Env seed (and SmoothGrad noise seed).")] = 0,
    mode: Annotated[
        str,
        typer.Option(
            help="'weighted' (the paper: pixel attributions of each representation dimension "
            "weighted by the policy's attribution of it) or 'direct' (policy output attributed "
            "through each path, the other held fixed; ~D/A times cheaper)."
        ),
    ] = "weighted",
    ig_steps: Annotated[int, typer.Option(help="Integrated Gradients steps.")] = 32,
    nt_samples: Annotated[int, typer.Option(help="SmoothGrad-Squared noise samples.")] = 5,
    scale: Annotated[
        str,
        typer.Option(
            help="Colour scale: 'row' (raw attribution, Σ|IG| over channels, one scale per row "
            "so that cameras compare) or 'panel' (each map ÷ its own maximum, as the paper)."
        ),
    ] = "row",
) -> None:
    """Policy saliency maps through the shared and private representations (paper appendix):
    Integrated Gradients + SmoothGrad-Squared per camera, drawn with a colour bar per row (raw
    units, or each panel ÷ its maximum with --scale panel); each panel prints its raw maximum."""
    from mvd.analysis.saliency import MODES, SCALES

    if mode not in MODES:
        raise ConfigError(f"--mode={mode!r} is invalid: allowed one of {', '.join(MODES)}")
    if scale not in SCALES:
        raise ConfigError(f"--scale={scale!r} is invalid: allowed one of {', '.join(SCALES)}")
    limits = {"--steps": (steps, 0), "--seed": (seed, 0), "--ig-steps": (ig_steps, 1),
              "--nt-samples": (nt_samples, 1)}  # fmt: skip
    for name, (value, low) in limits.items():
        if value < low:
            raise ConfigError(f"{name}={value} is invalid: allowed an integer >= {low}")
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise ConfigError(f"--out={str(out)!r} is invalid: allowed a file ending .png, .pdf, .svg")
    from mvd.checkpoint import CheckpointError, find_checkpoint
    from mvd.config import load_config_file

    if not checkpoint.exists():
        raise ConfigError(
            f"CHECKPOINT={str(checkpoint)!r} is invalid: allowed a checkpoint or a run folder"
        )
    try:  # as `serve` and `export` find it
        path, state = find_checkpoint(checkpoint, log=lambda m: err.print(m, markup=False))
    except CheckpointError as e:
        err.print(f"mvd-cluster saliency: {e}", markup=False)
        raise typer.Exit(1) from None
    saved = path.parent.parent / "config.json"
    if "config" in state:
        cfg = RunConfig.from_dict(state["config"])
    elif saved.is_file():
        cfg = RunConfig.from_dict(load_config_file(saved))
    else:
        raise ConfigError(f"CHECKPOINT={str(path)!r} is invalid: no config in it or beside it")
    from mvd.analysis.saliency import agent_from_state, draw_saliency, observe, raw_saliency

    obs, spec = observe(cfg, steps=steps, seed=seed)
    agent = agent_from_state(state, cfg, spec)
    try:
        raw = raw_saliency(
            agent,
            obs,
            mode=mode,
            ig_steps=ig_steps,
            nt_samples=nt_samples,
            seed=seed,
        )
    except ValueError as e:
        raise ConfigError(f"CHECKPOINT={str(path)!r} is invalid: {e}") from None
    title = f"{cfg.run_id} ({cfg.env.task}, {cfg.agent.method}): policy saliency, {path.name}"
    fig = draw_saliency(obs, raw, title=title, scale=scale)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    for cam, m in raw.items():
        private = "" if m.private is None else f", private max {m.private.max():.3g}"
        print(f"{cam}: shared max {m.shared.max():.3g}{private}")
    print(f"wrote {out}")


@app.command()
@usage_errors
def sweep(
    methods: Annotated[
        str,
        typer.Option(
            help="Comma-separated methods: mvd, mvd_shared_only, randomised, vib, "
            "single:<camera>, single:each (one per camera), mvd:reference, mvd:bilinear, "
            "mvd:no_shared_neg, mvd:no_private_neg."
        ),
    ] = "mvd,vib,mvd_shared_only,single:each",
    tasks: Annotated[
        str, typer.Option(help="Comma-separated task presets: " + ", ".join(PRESETS) + ".")
    ] = "panda-reach",
    seeds: Annotated[int, typer.Option(help="Seeds per task and method: 0 .. N-1.")] = 5,
    steps: o.StepsOpt = None,
    parallel: Annotated[int, typer.Option(help="Runs at a time (subprocesses).")] = 1,
    sets: o.SetOpt = None,
    runs_dir: Annotated[str, typer.Option(help="Folder of the run folders.")] = "runs",
    serial: Annotated[
        bool, typer.Option("--serial", help="Each run as `mvd-cluster serial` (default `up`).")
    ] = False,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the runs' commands and exit.")
    ] = False,
) -> None:
    """Run the paper's grid (tasks x methods x seeds), skipping finished runs, then draw
    <runs-dir>/figures/sweep.png and write <runs-dir>/sweeps/sweep-<time>.json (every
    invocation its own; <runs-dir>/sweep.json is the latest)."""
    from deploy.sweep import command, plan, run_sweep, skipped_combinations

    if parallel < 1:
        raise ConfigError(f"--parallel={parallel} is invalid: allowed an integer >= 1")
    task_list = [t.strip() for t in tasks.split(",") if t.strip()]
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    if not task_list:
        raise ConfigError(f"--tasks={tasks!r} is invalid: allowed one of {', '.join(PRESETS)}")
    if not method_list:
        raise ConfigError(f"--methods={methods!r} is invalid: allowed a comma-separated list")
    runs = plan(task_list, method_list, seeds, steps=steps, sets=sets or [], runs_dir=runs_dir)
    for combo in skipped_combinations(method_list, task_list):
        err.print(f"note: no run for {combo} (no such camera)", markup=False)
    if dry_run:
        for k, r in enumerate(runs):
            cmd = command(r, serial=serial, slot=k % parallel, parallel=parallel)
            print(f"{r.run_id}: mvd-cluster {' '.join(cmd[3:])}")
        return
    meta = {"tasks": task_list, "methods": method_list, "seeds": seeds, "serial": serial,
            "parallel": parallel, "steps": steps, "sets": sets or []}  # fmt: skip
    records = run_sweep(runs, runs_dir=runs_dir, serial=serial, parallel=parallel, meta=meta)
    failed = [r.run_id for r in records if r.status == "failed"]
    if failed:
        err.print(f"mvd-cluster sweep: {len(failed)} run(s) failed: {', '.join(failed)}")
        raise typer.Exit(1)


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


study_app = typer.Typer(
    help="Learning studies (studies/*.toml): advance in time-boxed slices, then report.",
    no_args_is_help=True,
)
app.add_typer(study_app, name="study")
StudyArg = Annotated[
    Path, typer.Argument(help="A study file (studies/*.toml).", show_default=False)
]
StateDirOpt = Annotated[
    Path | None,
    typer.Option(
        help="Run folders, checkpoints and study.json (default "
        "~/.cache/mvd-cluster/studies/<name>/).",
        show_default=False,
    ),
]
ResultsDirOpt = Annotated[
    Path | None,
    typer.Option(
        help="Report folder (default results/<name>/ beside the studies/ folder).",
        show_default=False,
    ),
]


def _study_dirs(study_file: Path, state_dir: Path | None, results_dir: Path | None) -> Any:
    from deploy.study import load_study
    from deploy.study_state import default_results_dir, default_state_dir

    study = load_study(study_file)
    return (
        study,
        state_dir or default_state_dir(study.name),
        results_dir or default_results_dir(study),
    )


@study_app.command("run")
@usage_errors
def study_run(
    study_file: StudyArg,
    for_: Annotated[
        str | None,
        typer.Option(
            "--for",
            help="Advance for at most this long (150m, 2h, 1h30m, 20s; required): the runs "
            "get SIGINT slice.stop_margin_s before the end and write their final checkpoint.",
            show_default=False,
        ),
    ] = None,
    state_dir: StateDirOpt = None,
    results_dir: ResultsDirOpt = None,
    restart: Annotated[
        list[str] | None,
        typer.Option(
            help="Start this run over from zero (repeatable): needed to go on after a change "
            "of the golden checksums (mvd.golden.code_version()).",
            show_default=False,
        ),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the schedule and the next command.")
    ] = False,
) -> None:
    """Advance a study: start or resume its runs in order (niced `mvd-cluster up`
    subprocesses) until the time is up; the next call goes on where this one stopped."""
    from deploy.study import parse_duration
    from deploy.study_run import dry_run_lines, run_study_slice

    study, state, results = _study_dirs(study_file, state_dir, results_dir)
    if dry_run:
        print("\n".join(dry_run_lines(study, state_dir=state, results_dir=results)))
        return
    if for_ is None:
        raise ConfigError("--for is missing: allowed a duration like 150m, 2h, 1h30m, 20s")
    for_s = parse_duration(for_)
    try:
        code = run_study_slice(
            study, state_dir=state, results_dir=results, for_s=for_s, restart=restart or []
        )
    except RuntimeError as e:  # another slice holds the state; golden.json unreadable
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(1) from None
    raise typer.Exit(code)


@study_app.command("report")
@usage_errors
def study_report(
    study_file: StudyArg, state_dir: StateDirOpt = None, results_dir: ResultsDirOpt = None
) -> None:
    """Write results/<name>/: each run's eval.csv and progress.csv, the figure in the paper's
    layout and a README.md with the success table, the runs, commits and code versions."""
    from deploy.study_report import write_report

    study, state, results = _study_dirs(study_file, state_dir, results_dir)
    report = write_report(study, state_dir=state, results_dir=results)
    for r in report.rows:
        cells = ", ".join(f"{c} {m:.2f}±{s:.2f}" for c, (m, s) in r.values.items())
        at = "-" if r.step is None else f"{r.step:,}"
        print(f"{r.label} (seeds {', '.join(map(str, r.seeds))}) at {at}: {cells or '-'}")
    print(f"wrote {report.folder} (from {report.source})")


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


if __name__ == "__main__":  # pragma: no cover
    app()
