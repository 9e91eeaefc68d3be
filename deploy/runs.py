"""Run names: the run folder as the one place a run is found, protected and resumed from.

The design in full: docs/design/deploy.runs.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy import options as o
from mvd.config import ConfigError, RunConfig, apply_overrides, load_config_file
from mvd.runlog import (
    LEARNER_LOCK,
    PROGRESS_COLUMNS,
    CsvLog,
    write_json,
)
from runtime.locks import lock_holder, try_lock

if TYPE_CHECKING:
    from protocol.messages import RunInfo

ENDPOINTS = "endpoints.json"
LOCK = "supervisor.lock"
REPLACED = "replaced"

IDENTITY = ("seed", "env.", "agent.")
"""Dotted-field prefixes that make the experiment: a resume must not change them."""
SALIENT = ("env.task", "agent.method", "env.cameras", "agent.base", "seed", "env.image_size")
"""The fields named first when several contradict."""
MAY_CHANGE = ("agent.device", "agent.threads", "agent.precision")
"""Fields under IDENTITY that a resume may change (where and how fast, not what is learnt)."""


class RunBusyError(RuntimeError):
    """The run's lock is held by a live process (the message names it)."""


def folder_of(runs_dir: str | Path, run: str) -> Path:
    return Path(runs_dir) / run


def exists(folder: Path) -> bool:
    """The folder holds a run (its config, results or checkpoints), not only empty folders."""
    return (folder / "config.json").is_file() or any(
        (folder / name).exists() for name in ("progress.csv", "eval.csv")
    )


# -- free ports and endpoints ------------------------------------------------------------------


def free_port() -> int:
    """A TCP port free on the loopback interface now (the OS's choice)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_listen() -> str:
    """A learner endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


def listen_given(listen: str | None, sets: Sequence[str] | None, config_file: Path | None) -> bool:
    """The user chose the learner's endpoints (--listen, --set network.listen=, a --config file
    with network.listen)."""
    if listen is not None or any(s.strip().startswith("network.listen") for s in sets or ()):
        return True
    if config_file is not None and config_file.is_file():
        return "listen" in (load_config_file(config_file).get("network") or {})
    return False


def client_endpoints(cfg: RunConfig) -> tuple[str, ...]:
    """Where the other roles of the run connect (protocol.session.open_transport's rule)."""
    return cfg.network.connect or cfg.network.listen


def write_endpoints(folder: Path, cfg: RunConfig) -> None:
    write_json(
        folder / ENDPOINTS,
        {
            "run_id": cfg.run_id,
            "listen": list(cfg.network.listen),
            "connect": list(client_endpoints(cfg)),
            "learner_mode": cfg.network.learner_mode,
            "pid": os.getpid(),
            "written": time.time(),
        },
    )


ACCESS_FOLDER = "access"
"""<run>/access/: the run's credentials when `network.access_control` is on."""


def write_access(folder: Path, cfg: RunConfig) -> Path:
    """The run's credentials (protocol.access: mode 0600, kept across resumes)."""
    from protocol.access import run_principals, write_credentials

    return write_credentials(
        folder / ACCESS_FOLDER, cfg.run_id, run_principals(cfg.actor.num_actors)
    )


def access_of(folder: Path) -> Path | None:
    """The run's credentials folder, if it has one (what a joining command authenticates with)."""
    from protocol.access import MANIFEST_FILE

    path = folder / ACCESS_FOLDER
    return path if (path / MANIFEST_FILE).exists() else None


def read_endpoints(folder: Path) -> tuple[str, ...] | None:
    """The endpoints a joining client connects to (None: no readable endpoints.json)."""
    try:
        data = json.loads((folder / ENDPOINTS).read_text())
        eps = tuple(str(e) for e in data["connect"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return eps or None


# -- the lock ----------------------------------------------------------------------------------


def holder(folder: Path) -> int | None:
    """The pid holding the run's lock (0 if it is held but the pid is unreadable), or None."""
    return lock_holder(folder / LOCK)


def is_live(folder: Path) -> bool:
    """A live supervisor or learner holds the run (a learner started alone, multi-host, holds
    learner.lock only)."""
    return holder(folder) is not None or lock_holder(folder / LEARNER_LOCK) is not None


def _busy(folder: Path, run: str, pid: object) -> RunBusyError:
    return RunBusyError(
        f"run {run} is live (pid {pid} holds its lock in {folder}): pick another --run, or join "
        f"it (mvd-cluster status --run {run} --runs-dir {folder.parent})"
    )


def check_not_live(folder: Path, run: str) -> None:
    """RunBusyError when a live supervisor or learner holds the run (creates nothing)."""
    pid = holder(folder)
    if pid is None:
        pid = lock_holder(folder / LEARNER_LOCK)
    if pid is not None:
        raise _busy(folder, run, pid or "?")


@contextlib.contextmanager
def hold(folder: Path, run: str) -> Iterator[None]:
    """Hold the run's lock while the body runs; RunBusyError when a live process holds it.
    The lock goes with the process (flock): a killed supervisor leaves no stale lock."""
    folder.mkdir(parents=True, exist_ok=True)
    f = try_lock(folder / LOCK)
    if f is None:
        raise _busy(folder, run, holder(folder) or "?")
    try:
        yield
    finally:
        f.close()


def replace_aside(folder: Path) -> Path:
    """`--new`: move the old run folder to <runs-dir>/replaced/<run>-<unix time>/."""
    dest = folder.parent / REPLACED / f"{folder.name}-{int(time.time())}"
    dest.parent.mkdir(parents=True, exist_ok=True)
    folder.rename(dest)
    return dest


# -- resume ------------------------------------------------------------------------------------


def _flat(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = tuple(v) if isinstance(v, list) else v
    return out


def contradictions(saved: RunConfig, wanted: RunConfig) -> list[tuple[str, Any, Any]]:
    """(field, saved value, wanted value) for every experiment field (IDENTITY) that differs."""
    a, b = _flat(saved.to_dict()), _flat(wanted.to_dict())
    bad = [
        (k, a.get(k), b.get(k))
        for k in sorted(set(a) | set(b))
        if k.startswith(IDENTITY) and not k.startswith(MAY_CHANGE) and a.get(k) != b.get(k)
    ]
    first = {k: n for n, k in enumerate(SALIENT)}
    return sorted(bad, key=lambda x: first.get(x[0], len(first)))


def _show(v: Any) -> str:
    return ",".join(map(str, v)) if isinstance(v, tuple) else repr(v)


def resume_config(
    folder: Path,
    preset: str | None,
    config_file: Path | None,
    sets: list[str] | None,
    **named: Any,
) -> RunConfig:
    """The config of a resumed run: its saved config with the given options over it.

    ConfigError (one line, the first contradicting field with both values) when the options, or
    the preset with them, would change what the run learns (IDENTITY)."""
    saved_dict = load_config_file(folder / "config.json")
    saved = RunConfig.from_dict(saved_dict)
    cfg = o.build_config("smoke", config_file, sets, saved=saved_dict, **named)
    checks: list[tuple[str | None, RunConfig]] = [(None, cfg)]
    if preset is not None:
        checks.insert(0, (f"--preset {preset}", o.build_config(preset, config_file, sets, **named)))
    for what, wanted in checks:
        bad = contradictions(saved, wanted)
        if bad:
            key, old, new = bad[0]
            option = o.name_options(key + "=").removesuffix("=")
            if what is None and option == key:
                given = any(x.strip().startswith(key + "=") for x in sets or ())
                what = f"--set {key}" if given else f"--config {config_file}"
            by = what or option
            more = f" (and {len(bad) - 1} more field(s))" if len(bad) > 1 else ""
            raise ConfigError(
                f"{by} contradicts run {saved.run_id}'s saved config: {key} is {_show(old)} in "
                f"the run, {_show(new)} with {by}{more}; resume without {by} or start over with "
                "--new"
            )
    return cfg


@dataclass(frozen=True)
class ResumePoint:
    checkpoint: Path
    updates: int
    env_steps: int
    replay: int | None
    """Transitions the checkpoint's replay holds (None: it carries none)."""

    def line(self, run: str) -> str:
        replay = "no replay" if self.replay is None else f"replay {self.replay:,} transitions"
        return (
            f"resuming run {run} from checkpoint {self.updates} at {self.env_steps:,} steps; "
            f"{replay}"
        )


def resume_point(folder: Path) -> ResumePoint | None:
    """What a resume starts from: the newest readable checkpoint (None: there is none)."""
    from mvd.checkpoint import load_latest  # torch: only when there is a run to resume

    found = load_latest(folder / "checkpoints", log=lambda _m: None)
    if found is None:
        return None
    path, state = found
    c = state["counters"]
    replay = None
    if state.get("replay") is not None:
        replay = 0
        for row in reversed(CsvLog(folder / "progress.csv", PROGRESS_COLUMNS).read()):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                if int(float(row["env_steps"])) <= int(c["env_steps"]):
                    replay = int(float(row["replay_size"]))
                    break
    return ResumePoint(path, int(c["updates"]), int(c["env_steps"]), replay)


def start_over(
    folder: Path,
    preset: str | None,
    config_file: Path | None,
    sets: list[str] | None,
    named: dict[str, Any],
    *,
    say: Callable[[str], object] = print,
) -> RunConfig:
    """`up --new` on a run that exists: its saved config with the options over it (the same
    experiment from step 0) unless --preset names another; the old folder moved aside."""
    saved = folder / "config.json"
    if preset is None and saved.is_file():
        base = "its saved config"
        cfg = o.build_config("smoke", config_file, sets, saved=load_config_file(saved), **named)
    else:
        base = f"preset {preset or 'panda-reach'}"
        cfg = o.build_config(preset or "panda-reach", config_file, sets, **named)
    o.check_up(cfg)
    aside = replace_aside(folder)
    say(f"--new: moved the old run {named['run']} to {aside}; starting it over from {base}")
    return cfg


def up_config(
    folder: Path,
    preset: str | None,
    config_file: Path | None,
    sets: list[str] | None,
    named: dict[str, Any],
    *,
    say: Callable[[str], object] = print,
) -> RunConfig:
    """`up`'s config: a new run's (preset, default panda-reach), or an existing run's saved one
    with the options over it, saying where it resumes from (`say`). ConfigError for options
    that contradict the run, a finished run without a larger budget, and what a cluster
    cannot do (`options.check_up`)."""
    run = named["run"]
    if (folder / "config.json").is_file():
        cfg = resume_config(folder, preset, config_file, sets, **named)
        point = resume_point(folder)
        ckpts = folder / "checkpoints"
        if point is None and (any(ckpts.glob("*.pt")) or any(ckpts.glob("*.corrupt"))):
            say(
                f"run {run}: no checkpoint in {ckpts} reads; the learner starts the run over "
                "only with --fresh"
            )
        elif point is None:
            say(
                f"run {run}: no checkpoint in {ckpts}; starting it from step 0 "
                "with its saved config"
            )
        elif point.env_steps >= cfg.total_steps:
            raise ConfigError(finished_message(run, point, cfg.total_steps))
        else:
            say(point.line(run))
    else:
        cfg = o.build_config(preset or "panda-reach", config_file, sets, **named)
    o.check_up(cfg)
    return cfg


def progress_steps(folder: Path) -> int:
    """The env steps of the run's last progress row (0: none): where a resume goes on from,
    near enough for an estimate (the checkpoint may be a little behind)."""
    try:
        rows = CsvLog(folder / "progress.csv", PROGRESS_COLUMNS).read()
        return int(float(rows[-1]["env_steps"])) if rows else 0
    except (OSError, ValueError, KeyError):
        return 0


def finished_message(run: str, point: ResumePoint, total_steps: int) -> str:
    return (
        f"run {run} is finished: {point.env_steps:,} env steps of a budget of {total_steps:,}; "
        f"pass --steps above {point.env_steps} to train on, or --new to start over"
    )


# -- joining a run -----------------------------------------------------------------------------


def join_config(
    runs_dir: str | None,
    run: str | None,
    preset: str | None,
    config_file: Path | None,
    sets: list[str] | None,
    *,
    connect: str | None = None,
    role: str = "status",
    **named: Any,
) -> RunConfig:
    """The config a command that joins run `run` works with, as role `role`: the run folder's
    config.json and endpoints.json when the folder is here; else, with --connect (a run on
    another host), the config its learner serves (`fetch_run_config`). `--preset` is used only
    when the learner does not answer, and refused where it contradicts what the learner says.
    ConfigError when none of them is there."""
    if run is not None:
        folder = folder_of(runs_dir or "runs", run)
        if (folder / "config.json").is_file():
            saved = load_config_file(folder / "config.json")
            cfg = o.build_config(
                "smoke", config_file, sets, saved=saved, runs_dir=runs_dir, connect=connect, **named
            )
            eps = read_endpoints(folder) if connect is None else None
            if eps is not None:
                cfg = apply_overrides(cfg, {"network.connect": ",".join(eps)})
            return cfg
        if connect is not None:
            return _join_remote(runs_dir, run, preset, config_file, sets, connect, role, named)
    if preset is None:
        where = f"{folder_of(runs_dir or 'runs', run)}/config.json" if run else "--run"
        raise ConfigError(
            f"--run={run!r} is invalid: no run folder here ({where} is missing); pass "
            "--runs-dir to find it, or --connect to join a run on another host"
        )
    return o.build_config(
        preset, config_file, sets, run=run, runs_dir=runs_dir, connect=connect, **named
    )


JOIN_WAIT_S = 30.0
"""Seconds a joining command waits for the learner to answer with the config (it may be
starting: a loaded 2-core machine takes tens of seconds to build the networks)."""
REMOTE_DROPPED = ("network", "runs_dir")
"""What a joiner never takes from a learner's config: how it reaches the run (its own
--connect, --set network.*) and where it keeps files are this host's business."""


def fetch_run_config(
    cfg: RunConfig, role: str, *, wait_s: float = JOIN_WAIT_S, timeout_s: float = 5.0
) -> RunInfo | None:
    """Ask run `cfg.run_id`'s learner (at `cfg.network`'s endpoints, as `role`) for its config.

    Asks again every half second for `wait_s` (a learner that is starting declares the
    queryable only after its networks are built), saying so once on stderr. None when nothing
    answered `keys.config_key` in that time (no such run there, or a learner older than the
    queryable); RuntimeError when nothing answers at the endpoints after `wait_s`. A reply that
    does not decode as this run's `RunInfo` is never taken for the run's config."""
    from protocol import keys
    from protocol.codec import DecodeError, decode
    from protocol.messages import RunInfo
    from protocol.session import open_transport

    deadline = time.monotonic() + wait_s
    transport = open_transport(cfg.network, role, wait_s=wait_s)  # type: ignore[arg-type]
    said = False
    try:
        while True:
            payload = transport.get(keys.config_key(cfg.run_id), timeout=timeout_s)
            if payload is not None:
                try:
                    info = decode(payload, expected_run=cfg.run_id, expect=RunInfo)
                except DecodeError:
                    pass  # not this run's config: ask again until the deadline
                else:
                    return info
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if not said:
                print(
                    f"waiting up to {wait_s:.0f} s for run {cfg.run_id}'s learner to send its "
                    "config",
                    file=sys.stderr,
                )
                said = True
            time.sleep(min(0.5, left))
    finally:
        transport.close()


def _join_remote(
    runs_dir: str | None,
    run: str,
    preset: str | None,
    config_file: Path | None,
    sets: list[str] | None,
    connect: str,
    role: str,
    named: dict[str, Any],
) -> RunConfig:
    """`join_config` for a run whose folder is on another host: its learner's config, this
    host's network settings and runs dir, the given options over it."""
    from mvd.golden import code_version

    # How to reach the learner: this command's own network options (the preset does not matter).
    probe = o.build_config(preset or "smoke", config_file, sets, run=run, connect=connect)
    try:
        info = fetch_run_config(probe, role, wait_s=JOIN_WAIT_S)
    except RuntimeError as e:
        if preset is None:
            why = connection_error(e, probe.network.connect, run)
            raise ConfigError(f"--run={run!r} is invalid: no run folder here, and {why}") from None
        info = None
    if info is None:
        if preset is None:
            raise ConfigError(
                f"--run={run!r} is invalid: no run folder here, and nothing at {connect} serves "
                f"run {run}'s config (mvd/{run}/config: is the run live there, with this "
                "version of mvd-cluster?); pass --preset to join with a preset's settings"
            )
        print(
            f"warning: run {run}'s learner at {connect} did not send its config; joining with "
            f"--preset {preset}",
            file=sys.stderr,
        )
        return o.build_config(
            preset, config_file, sets, run=run, runs_dir=runs_dir, connect=connect, **named
        )
    remote = {k: v for k, v in info.config_dict().items() if k not in REMOTE_DROPPED}
    try:
        saved = RunConfig.from_dict(remote)
        cfg = o.build_config(
            "smoke", config_file, sets, saved=remote, runs_dir=runs_dir, connect=connect, **named
        )
    except ConfigError as e:
        raise ConfigError(
            f"run {run}'s config from its learner at {connect} does not load here ({e}); is "
            "mvd-cluster the same version on both hosts?"
        ) from None
    if preset is not None:
        bad = contradictions(saved, o.build_config(preset, config_file, sets, **named))
        if bad:
            key, theirs, ours = bad[0]
            raise ConfigError(
                f"--preset {preset} contradicts run {run}'s config (from its learner at "
                f"{connect}): {key} is {_show(theirs)} in the run, {_show(ours)} in the "
                "preset; join without --preset"
            )
    if info.code_version != code_version():
        print(
            f"warning: run {run}'s learner runs update code {info.code_version}, this host "
            f"{code_version()} (mvd.golden.code_version): the two installs differ",
            file=sys.stderr,
        )
    return cfg


# -- messages ----------------------------------------------------------------------------------


def one_line(e: BaseException | str) -> str:
    """An error's text on one line, without the Rust source location Zenoh appends."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e))
    return " ".join(text.split())


def connection_error(e: BaseException, endpoints: Sequence[str], run: str | None = None) -> str:
    """One line for a session that could not open: which endpoint, why (Zenoh's reason without
    its Rust source location), what to check."""
    why = str(e).split(": ", 1)[-1] if "cannot open" in str(e) else str(e)
    why = one_line(why).rstrip(".!")
    where = ", ".join(endpoints) or "the configured endpoints"
    check = f"mvd-cluster status --run {run}" if run else "that the learner or router runs"
    return (
        f"cannot reach {where} ({why}); check that it is up ({check}), the address and port "
        "(--connect), and a TLS/auth network.config_file if the router uses one"
    )
