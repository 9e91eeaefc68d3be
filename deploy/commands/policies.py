"""Policies out of a run: `serve` (the policy server), `export`, `video`, `saliency`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from deploy import options as o
from deploy.commands.common import (
    LastOpt,
    SourceHelp,
    check_cameras,
    check_onlookers,
    describe,
    err,
    load_source,
    offline_fail,
    open_role_transport,
)
from mvd.config import ConfigError, RunConfig
from mvd.envs.specs import task_spec

if TYPE_CHECKING:
    from actors.policy_server import LoadedPolicy
    from protocol.zenoh_transport import ZenohSettings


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
    last: LastOpt = False,
    insecure: Annotated[
        bool,
        typer.Option(
            "--insecure",
            help="Allow a --listen address other than loopback: the policy server has no "
            "access control, so anyone who reaches the port can ask it for actions.",
        ),
    ] = False,
) -> None:
    """Serve a trained policy: robots send the frames of the cameras they have (any subset)
    and get the deterministic action back (queryable mvd/RUN/policy/act). With --follow, the
    policy of a live run, kept on its newest weights.

    Deterministic requests (the default): the same frames give the same action. With several
    cameras, the pair i, j that builds z is drawn from a generator seeded by a hash of the
    request's frames and proprio, never from state shared between requests. deterministic=False
    requests sample the action, their pair drawn from the policy's generator (run seed)."""
    settings = serve_settings(listen, mode, connect, follow, threads, insecure=insecure)
    if checkpoint is None and follow is None:
        raise ConfigError(
            "CHECKPOINT is missing: allowed a checkpoint, run folder or exported folder, "
            "or --follow RUN"
        )
    from actors.policy_server import PolicyServer, WeightsFollower, run_policy_server
    from runtime.process import setup_logging, stop_on_signals, torch_threads

    # the same rule as export, video and evaluate --checkpoint: a run folder means its best
    # policy, --last its newest checkpoint
    loaded = None if checkpoint is None else load_source(checkpoint, "CHECKPOINT", best=not last)
    follow_cfg = None
    if follow is not None:
        follow_cfg, loaded = follow_run(follow, runs_dir, connect, loaded, checkpoint)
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
        run_transport = open_role_transport(follow_cfg, "policy_server")
        follower = WeightsFollower(server, run_transport, follow_cfg)
    source = f"run {follow_cfg.run_id} (live)" if follow_cfg else describe(loaded)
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


def serve_settings(
    listen: str,
    mode: str,
    connect: str | None,
    follow: str | None,
    threads: int,
    *,
    insecure: bool,
) -> ZenohSettings:
    """The policy server's own session (robots connect to it), its options checked."""
    from protocol.zenoh_transport import ZenohSettings

    if mode not in ("router", "peer"):
        raise ConfigError(f"--mode={mode!r} is invalid: allowed one of 'router', 'peer'")
    if threads < 1:
        raise ConfigError(f"--threads={threads!r} is invalid: allowed an integer >= 1")
    if not insecure and not loopback_only(listen):
        raise ConfigError(
            f"--listen={listen!r} is invalid without --insecure: the policy server has no "
            "access control, so an address other than loopback (127.0.0.1, ::1, localhost) "
            "opens it to every host that reaches the port; allowed a loopback endpoint, or add "
            "--insecure on a network you trust"
        )
    # with --follow, --connect names the live run's endpoints (follow_run), not a router's
    eps = () if follow else tuple(e.strip() for e in (connect or "").split(",") if e.strip())
    try:
        return ZenohSettings(mode=mode, listen=(listen,), connect=eps)  # type: ignore[arg-type]
    except ValueError as e:
        raise ConfigError(f"--listen/--connect is invalid: {e}") from None


def follow_run(
    follow: str,
    runs_dir: str | None,
    connect: str | None,
    loaded: LoadedPolicy | None,
    checkpoint: Path | None,
) -> tuple[RunConfig, LoadedPolicy]:
    """`serve --follow`: the live run's config (its folder here, else the checkpoint's own run,
    else what its learner serves at --connect) and the policy to serve until its weights come
    (`loaded`, else the run folder's newest checkpoint, else version 0)."""
    from actors.policy_server import LoadError, fresh_policy, load_policy, tensor_mismatch
    from mvd.config import load_config_file

    folder = Path(follow)
    if not (folder / "config.json").is_file():
        folder = Path(runs_dir or "runs") / follow
    saved = folder / "config.json"
    if saved.is_file():
        from deploy.runs import read_endpoints

        eps = None if connect else read_endpoints(folder)  # the live run's own port
        cfg = o.build_config(
            "smoke",
            saved=load_config_file(saved),
            connect=connect or (",".join(eps) if eps else None),
        )
    elif loaded is not None and loaded.cfg.run_id == follow:  # another host: no run folder
        cfg = o.build_config("smoke", saved=loaded.cfg.to_dict(), connect=connect)
    elif connect is not None:  # another host: the run's learner serves its config
        from deploy.runs import join_config

        cfg = join_config(runs_dir, follow, None, None, None, connect=connect, role="policy_server")
    else:
        raise ConfigError(
            f"--follow={follow!r} is invalid: allowed a run folder or a run id under "
            f"--runs-dir with a config.json (no {saved}), or a run id with --connect (its "
            "learner serves the config)"
        )
    if loaded is None:
        try:
            loaded = load_policy(folder)  # its newest checkpoint: a good start
        except LoadError:
            loaded = fresh_policy(cfg)
    mismatch = tensor_mismatch(loaded.policy, cfg)
    if mismatch:
        raise ConfigError(f"CHECKPOINT={str(checkpoint)!r} is invalid: {mismatch}")
    return cfg, loaded


def loopback_only(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (tcp/HOST:PORT, ...) listens on loopback only."""
    import ipaddress

    address = endpoint.split("/", 1)[-1].split("#", 1)[0]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False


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
    loadable anywhere with `from mvd import export; export.load(OUT)` (no Zenoh)."""
    from mvd.export import DTYPES, is_policy_dir

    if dtype not in DTYPES:
        raise ConfigError(f"--dtype={dtype!r} is invalid: allowed one of {', '.join(DTYPES)}")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not is_policy_dir(out))):
        raise ConfigError(
            f"--out={str(out)!r} is invalid: allowed a new or empty folder, or an exported one"
        )
    from actors.offline import export_policy

    load_source(source, "SOURCE", best=not last)  # a usage error if there is no policy
    loaded, notes = export_policy(source, out, last=last, dtype=dtype)  # type: ignore[arg-type]
    for note in notes:
        err.print(f"note: {note}", markup=False)
    print(f"exported {describe(loaded)} to {out} ({dtype})")


def video(
    source: Annotated[Path, typer.Argument(help=SourceHelp, show_default=False)],
    out: Annotated[Path, typer.Option(help="The MP4 to write.")] = Path("episode.mp4"),
    cameras: Annotated[
        str | None,
        typer.Option(
            help="Cameras the policy acts on: a camera set, a+b (default all).",
            show_default=False,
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
    onlooker: Annotated[
        str | None,
        typer.Option(
            help="Other cameras of the task drawn beside the policy's for whoever watches, "
            "never given to the policy (a+b): a single-camera policy seen from outside.",
            show_default=False,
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
    loaded = load_source(source, "SOURCE", best=not last)
    cams = check_cameras(cameras, loaded.cfg)
    schedule = offline_fail(fail, loaded.cfg)
    watchers = check_onlookers(onlooker, loaded.cfg, cams)
    from actors.offline import render_video

    drawn = len(cams) + len(watchers)
    err.print(
        f"filming {describe(loaded)}: one episode of up to "
        f"{task_spec(loaded.cfg.env.task).episode_steps} env steps, {drawn} camera(s) drawn "
        "per step",
        markup=False,
    )
    info, r = render_video(loaded, cams, out, seed=seed, fail_schedule=schedule, onlookers=watchers)
    print(
        f"wrote {info.path}: {info.frames} frames {info.size[0]}x{info.size[1]} at {info.fps} "
        f"fps; {describe(loaded)}, cameras {r.camera_set}: return {r.mean_return:.2f}, "
        f"success {'yes' if r.success_rate else 'no'}"
    )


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
    limits = {
        "--steps": (steps, 0),
        "--seed": (seed, 0),
        "--ig-steps": (ig_steps, 1),
        "--nt-samples": (nt_samples, 1),
    }
    for name, (value, low) in limits.items():
        if value < low:
            raise ConfigError(f"{name}={value} is invalid: allowed an integer >= {low}")
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise ConfigError(f"--out={str(out)!r} is invalid: allowed a file ending .png, .pdf, .svg")
    from mvd.checkpoint import CheckpointError, find_checkpoint

    if not checkpoint.exists():
        raise ConfigError(
            f"CHECKPOINT={str(checkpoint)!r} is invalid: allowed a checkpoint or a run folder"
        )
    try:  # as `serve` and `export` find it
        path, state = find_checkpoint(checkpoint, log=lambda m: err.print(m, markup=False))
    except CheckpointError as e:
        err.print(f"mvd-cluster saliency: {e}", markup=False)
        raise typer.Exit(1) from None
    from deploy.cost import wall_time
    from mvd.analysis.saliency import (
        agent_from_state,
        checkpoint_config,
        draw_saliency,
        observe,
        raw_saliency,
        saliency_cost,
    )

    cfg = checkpoint_config(state, path.parent.parent / "config.json")
    if cfg is None:
        raise ConfigError(f"CHECKPOINT={str(path)!r} is invalid: no config in it or beside it")

    obs, spec = observe(cfg, steps=steps, seed=seed)
    agent = agent_from_state(state, cfg, spec)
    try:
        cost = saliency_cost(agent, obs, mode=mode, ig_steps=ig_steps, nt_samples=nt_samples)
        err.print(
            f"saliency of {path.name} ({mode}): {cost.passes:,} image passes through an encoder "
            f"(forward and backward); about {wall_time(cost.seconds)} on this machine "
            f"({cost.pass_s * 1000:.2f} ms a pass, timed on {cost.probed} just now)",
            markup=False,
        )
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
