"""Running a cluster: `up`, the single roles (`learner`, `actor`: multi-host use), `serial`,
`status`, `router`."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from deploy import options as o
from deploy.commands.common import JoinPresetOpt, err, resolve, run_role_command, say
from mvd.config import ConfigError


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
    named = o.named_options(locals())
    if not r.listen_given(listen, sets, config_file):
        named["listen"] = r.free_listen()
    folder = r.folder_of(runs_dir or "runs", run)
    try:
        r.check_not_live(folder, run)  # nothing is created before the config is valid
        if new and r.exists(folder):
            cfg = r.start_over(folder, preset_name, config_file, sets, named, say=say)
        else:
            cfg = r.up_config(folder, preset_name, config_file, sets, named, say=say)
        o.check_device(cfg)
        from deploy.cost import estimate

        say(estimate(cfg, r.progress_steps(folder), say=say).line(f"run {run}"))
        from deploy.supervisor import Supervisor

        with r.hold(folder, run):
            code = Supervisor(cfg, fresh=fresh).run(live=not no_live, log_every_s=log_every)
    except r.RunBusyError as e:
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(2) from None
    raise typer.Exit(code)


def prepare(
    run: Annotated[
        str | None,
        typer.Option(help="Name of the run (a folder under --runs-dir).", show_default=False),
    ] = None,
    actors: o.ActorsOpt = None,
    evaluators: o.EvaluatorsOpt = None,
    preset_name: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="Task preset of a new run (default panda-reach). A run that exists keeps its "
            "saved config: a --preset that contradicts it is refused.",
        ),
    ] = None,
    steps: o.StepsOpt = None,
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
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
    show: Annotated[
        str,
        typer.Option(
            "--print",
            help="What to print on stdout: 'commands' (each role's command line) or "
            "'camera-sets' (the evaluators' camera sets, one a line: 'all' or cameras joined "
            "by '+'; what the Slurm script reads).",
        ),
    ] = "commands",
) -> None:
    """Write a run folder for roles that an engine starts (Slurm, Kubernetes, Compose: deploy/):
    config.json and the credentials of the learner, --actors actors and the evaluators. Starts
    nothing. A run that exists keeps its saved config and resumes from its checkpoint (its
    options are checked against it, as `up` does); a finished run without a larger --steps is
    refused. Prints the role commands."""
    from deploy import runs as r
    from mvd.config import save_config

    if run is None:
        raise ConfigError("--run is missing: allowed a run name (a folder under --runs-dir)")
    if show not in ("commands", "camera-sets"):
        raise ConfigError(f"--print={show!r} is invalid: allowed commands, camera-sets")
    named = o.named_options(locals())
    folder = r.folder_of(runs_dir or "runs", run)
    r.check_not_live(folder, run)
    cfg = r.up_config(folder, preset_name, config_file, sets, named, say=say)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(cfg, folder / "config.json")
    access = r.write_access(folder, cfg) if cfg.network.access_control else None
    from deploy.recipes import role_lines
    from mvd.config import camera_set_name, eval_camera_sets, train_cameras

    say(
        f"run {run}: {folder / 'config.json'} ({cfg.total_steps:,} env steps, "
        f"{cfg.actor.num_actors} actors)"
    )
    if access is not None:
        say(f"credentials: {access} (every role gets MVD_ACCESS_DIR={access})")
    if show == "camera-sets":
        for cs in eval_camera_sets(cfg):
            print(camera_set_name(cs, train_cameras(cfg)), flush=True)
        return
    for line in role_lines(cfg, folder):
        print(line, flush=True)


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
    cfg = resolve(
        preset_name,
        config_file,
        [*(sets or []), *([f"network.learner_mode={mode}"] if mode is not None else [])],
        run=run,
        listen=listen,
        connect=connect,
        device=device,
        runs_dir=runs_dir,
    )
    o.check_device(cfg)
    from learner.worker import run_learner

    run_role_command(cfg, "learner", "learner", lambda t, stop: run_learner(cfg, t, stop))


def actor(
    index: Annotated[
        str,
        typer.Option(
            help="Actor index, unique in the run: it names the actor, seeds its env (seed + "
            "1000*(k+1)) and picks its credentials. 'auto': the engine's copy number "
            "(MVD_ACTOR_INDEX, SLURM_PROCID, a StatefulSet pod's NAME-K, a Compose "
            "PROJECT-actor-K; deploy/placement.py).",
        ),
    ] = "0",
    preset_name: o.PresetOpt = "panda-reach",
    run: o.RunOpt = None,
    connect: o.ConnectOpt = None,
    mode: o.ModeOpt = None,
    runs_dir: o.RunsDirOpt = None,
    config_file: o.ConfigOpt = None,
    sets: o.SetOpt = None,
) -> None:
    """Run one actor role alone (multi-host use)."""
    from deploy.placement import actor_index

    try:
        k = actor_index(index)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    cfg = resolve(
        preset_name, config_file, sets, run=run, connect=connect, mode=mode, runs_dir=runs_dir
    )
    from actors.worker import run_actor

    run_role_command(cfg, "actor", f"actor{k}", lambda t, stop: run_actor(cfg, k, t, stop))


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
    cfg = resolve(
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
        o.check_device(cfg)
        from deploy.cost import estimate

        say(estimate(cfg, say=say).line(f"serial run {run}"))
        from deploy.serial import run_serial  # torch: after the refusals (a 2 s import)

        with r.hold(folder, run):
            run_serial(cfg)
    except r.RunBusyError as e:
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(2) from None


def status(
    run: o.JoinRunOpt = None,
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

    cfg = join_config(runs_dir, run, preset_name, config_file, sets, connect=connect, role="status")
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
    from runtime.process import setup_logging, stop_on_signals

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
