"""What a study and a sweep share to start a run: the method names (`METHODS`,
'single:<camera>') as `up` options, the run ids, the `up` command line, and `spawn_run`: `up`
(or `serial`) as a subprocess logging to the run's log, told not to print its own cost, in a
session of its own when the caller handles Ctrl-C itself (a study stops its runs with SIGINT)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Mapping, Sequence
from typing import IO, Any

from deploy.cost import NO_ESTIMATE_ENV
from mvd.config import PRESETS
from mvd.envs.specs import task_spec

METHODS: dict[str, dict[str, str]] = {
    "mvd": {"agent.method": "mvd"},
    "mvd_shared_only": {"agent.method": "mvd_shared_only"},
    "randomised": {"agent.method": "randomised"},
    "vib": {"agent.method": "vib"},
    "mvd:reference": {"agent.method": "mvd", "agent.mvd.variant": "reference"},
    "mvd:bilinear": {"agent.method": "mvd", "agent.mvd.similarity": "bilinear"},
    "mvd:bilinear_normalised": {
        "agent.method": "mvd",
        "agent.mvd.similarity": "bilinear_normalised",
    },
    "mvd:no_shared_neg": {"agent.method": "mvd", "agent.mvd.shared_negatives": "false"},
    "mvd:no_private_neg": {"agent.method": "mvd", "agent.mvd.private_negatives": "false"},
}
"""Method name -> dotted config overrides (agent.method goes on the command line as --method)."""


def cameras_of(preset_name: str) -> tuple[str, ...]:
    """The cameras of a task preset's task (what 'single:<camera>' may name)."""
    return task_spec(PRESETS[preset_name]["env"]["task"]).cameras


def run_id(preset: str, method: str, seed: int) -> str:
    """A run's id in a study or a sweep: ``<preset>-<method, ':' as '-'>-s<seed>``."""
    return f"{preset}-{method.replace(':', '-')}-s{seed}"


def method_options(method: str) -> tuple[dict[str, Any], list[str]]:
    """A method name (a key of METHODS, or 'single:<camera>') as `up`'s named options and its
    `--set` items."""
    if method.startswith("single:"):
        return {"method": "single", "cameras": method.split(":", 1)[1]}, []
    extra = dict(METHODS[method])
    named = {"method": extra.pop("agent.method")}
    return named, [f"{k}={v}" for k, v in extra.items()]


def up_args(preset: str, named: Mapping[str, Any], sets: Sequence[str]) -> list[str]:
    """The command-line arguments of `up` (or `serial`) for a preset, named options (`run`,
    `runs_dir`: `--run`, `--runs-dir`) and `--set` items."""
    args = ["--preset", preset]
    for name, value in named.items():
        args += [f"--{name.replace('_', '-')}", str(value)]
    for item in sets:
        args += ["--set", item]
    return args


def spawn_run(cmd: list[str], log: IO[bytes], *, own_session: bool) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", NO_ESTIMATE_ENV: "1"}
    return subprocess.Popen(
        cmd,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=own_session,
    )
