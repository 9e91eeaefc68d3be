"""CLI options that map one-to-one onto config fields, and the function that builds a RunConfig.

The CLI adds no logic: every option here is a dotted config field (`OPTION_FIELDS`), its help
text is that field's docstring, and its value is validated by the config's `__post_init__`.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from mvd.config import (
    PRESETS,
    ActorConfig,
    AgentConfig,
    ConfigError,
    EnvConfig,
    EvaluatorConfig,
    LearnerConfig,
    LoggingConfig,
    MVDConfig,
    NetworkConfig,
    RunConfig,
    apply_overrides,
    eval_camera_sets,
    field_doc,
    load_config_file,
    merge_dicts,
    train_cameras,
)
from mvd.suggest import did_you_mean

_SECTIONS: dict[str, type] = {
    "": RunConfig,
    "env": EnvConfig,
    "agent": AgentConfig,
    "agent.mvd": MVDConfig,
    "actor": ActorConfig,
    "learner": LearnerConfig,
    "evaluator": EvaluatorConfig,
    "network": NetworkConfig,
    "logging": LoggingConfig,
}


def doc(dotted: str) -> str:
    """The docstring of a dotted config field, for --help."""
    section, _, name = dotted.rpartition(".")
    return field_doc(_SECTIONS[section], name)


# option name (the python parameter) -> dotted config field
OPTION_FIELDS = {  # every key is an option of some command (tests/test_cli.py checks it)
    "run": "run_id",
    "seed": "seed",
    "steps": "total_steps",
    "runs_dir": "runs_dir",
    "cameras": "env.cameras",
    "method": "agent.method",
    "base": "agent.base",
    "device": "agent.device",
    "precision": "agent.precision",
    "actors": "actor.num_actors",
    "init_steps": "learner.init_steps",
    "utd": "learner.updates_per_step",
    "evaluators": "evaluator.camera_sets",
    "eval_every": "evaluator.eval_every",
    "eval_episodes": "evaluator.eval_episodes",
    "fail": "evaluator.fail_schedule",
    "mode": "network.mode",
    "listen": "network.listen",
    "connect": "network.connect",
}

PresetOpt = Annotated[
    str,
    typer.Option(
        "--preset", help="Task preset (the paper's hyperparameters): " + ", ".join(PRESETS) + "."
    ),
]
ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="TOML/YAML/JSON file merged over the preset.")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override any config field (every one: docs/config.md): --set "
        "agent.mvd.variant=reference. Layers: preset < --config < --set < the named options.",
    ),
]


# Where a field's docstring says something wrong or incomplete for the command line (the
# docstrings live in mvd/config.py: the fix belongs there too, see issue 16's report).
_HELP_FIXES = {
    "the run folder is <runs-dir>/<run>/": "the run folder is <runs-dir>/<run>/ (--runs-dir, "
    "default ./runs)",
}
_DEFAULT_NOTES = {
    "run": "<preset>-<date>-<time>",
    "runs_dir": "runs",
    "listen": "for `up` a free port on 127.0.0.1, written to <runs-dir>/<run>/endpoints.json; "
    "for `learner` the config's network.listen",
    "connect": "the run's endpoints.json, else the learner's network.listen",
}


def default_note(name: str) -> str:
    """'(default: ...)' of an option whose None means 'the preset's value', shown for the
    default presets of `up` (panda-reach) and `serial` (smoke), or the note of `_DEFAULT_NOTES`."""
    if name in _DEFAULT_NOTES:
        return f" (default: {_DEFAULT_NOTES[name]})"

    def shown(preset_name: str) -> str:
        value: Any = RunConfig.from_dict(PRESETS[preset_name]).to_dict()
        for part in OPTION_FIELDS[name].split("."):
            value = value[part]
        if isinstance(value, list | tuple):
            value = "+".join(map(str, value)) or "all"
        text = f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else value
        return str(text) if text != "" else "''"

    big, small = shown("panda-reach"), shown("smoke")
    values = big if big == small else f"panda-reach {big}, smoke {small}"
    return f" (default: the preset's: {values})"


def help_of(name: str) -> str:
    text = doc(OPTION_FIELDS[name])
    for wrong, right in _HELP_FIXES.items():
        text = text.replace(wrong, right)
    return text + default_note(name)


def _opt(name: str, tp: Any) -> Any:
    flag = "--" + name.replace("_", "-")
    return Annotated[tp | None, typer.Option(flag, help=help_of(name), show_default=False)]


RunOpt = _opt("run", str)
JoinRunOpt = Annotated[
    str | None,
    typer.Option(
        "--run",
        help=doc("run_id").replace("Run name:", "The run to join, by name:", 1),
        show_default=False,
    ),
]
SeedOpt = _opt("seed", int)
StepsOpt = _opt("steps", int)
RunsDirOpt = _opt("runs_dir", str)
CamerasOpt = _opt("cameras", str)
MethodOpt = _opt("method", str)
BaseOpt = _opt("base", str)
DeviceOpt = _opt("device", str)
PrecisionOpt = _opt("precision", str)
ActorsOpt = _opt("actors", int)
InitStepsOpt = _opt("init_steps", int)
UtdOpt = _opt("utd", float)
EvaluatorsOpt = _opt("evaluators", str)
EvalEveryOpt = _opt("eval_every", int)
EvalEpisodesOpt = _opt("eval_episodes", int)
FailOpt = _opt("fail", str)
ModeOpt = _opt("mode", str)
ListenOpt = _opt("listen", str)
ConnectOpt = _opt("connect", str)


def build_config(
    preset: str,
    config_file: Path | None = None,
    sets: list[str] | None = None,
    *,
    saved: dict[str, Any] | None = None,
    **named: Any,
) -> RunConfig:
    """Preset (or `saved`, a saved run's config), then the config file, then --set
    overrides, then named options (None = unset)."""
    if saved is None and preset not in PRESETS:
        raise ConfigError(
            f"--preset={preset!r} is invalid{did_you_mean([preset], PRESETS)}: "
            f"allowed one of {', '.join(PRESETS)}"
        )
    data: dict[str, Any] = saved if saved is not None else PRESETS[preset]
    if config_file is not None:
        if not config_file.exists():
            raise ConfigError(f"--config={str(config_file)!r} is invalid: no such file")
        data = merge_dicts(data, load_config_file(config_file))
    cfg = RunConfig.from_dict(data)
    overrides: dict[str, Any] = {}
    for item in sets or []:
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"--set={item!r} is invalid: allowed KEY=VALUE, e.g. agent.lr=3e-4")
        overrides[key.strip()] = value.strip()
    for name, value in named.items():
        if value is not None:
            if name == "cameras" and isinstance(value, str):
                value = "+".join(one_camera_set(value))
            overrides[OPTION_FIELDS[name]] = value
    return apply_overrides(cfg, overrides) if overrides else cfg


def named_options(values: dict[str, Any]) -> dict[str, Any]:
    """The config options among a command's parameters (`locals()`), for `build_config`."""
    return {k: v for k, v in values.items() if k in OPTION_FIELDS}


def one_camera_set(text: str, option: str = "--cameras") -> tuple[str, ...]:
    """The cameras of a one-set option: a+b; the older a,b is read as a+b with a note on stderr
    (mvd.config.CAMERA_SETS)."""
    names = tuple(c.strip() for c in text.replace(",", "+").split("+") if c.strip())
    if "," in text and "+" not in text and len(names) > 1:
        new = "+".join(names)
        print(
            f"note: {option} {text}: a camera set is written {new} (',' separates sets); "
            f"read as {new}",
            file=sys.stderr,
            flush=True,
        )
    return names


def name_options(message: str) -> str:
    """Name the CLI option in a config error: 'agent.method=x' -> '--method (agent.method)=x'."""
    for option, dotted in OPTION_FIELDS.items():
        if message.startswith(dotted + "="):
            return f"--{option.replace('_', '-')} ({dotted})" + message[len(dotted) :]
    return message


# -- combinations the config allows but a command cannot do ---------------------------------------


def check_up(cfg: RunConfig) -> None:
    """What the config allows but a cluster (`up`) cannot do: ConfigError naming the field."""
    if cfg.actor.num_actors < 1:
        raise ConfigError(
            f"--actors (actor.num_actors)={cfg.actor.num_actors} is invalid: allowed an integer "
            "in [1, 256] for `up` (the learner would wait for data forever)"
        )
    check_fail_schedule(cfg)
    check_fail_leaves_camera(cfg.evaluator.fail_schedule, *eval_camera_sets(cfg))


def check_device(cfg: RunConfig) -> None:
    """A learner on this machine needs the device it names: `agent.device=cuda` where torch has
    no CUDA (the CPU build, no GPU) is a ConfigError now, not a learner crash later. Only the
    commands that run the learner here check (`prepare` may write a GPU run on a CPU host)."""
    device = cfg.agent.device
    if not device.startswith("cuda"):
        return
    import torch  # only for a CUDA config: the CLI starts without torch

    if not torch.cuda.is_available():
        why = "this torch is a CPU build" if torch.version.cuda is None else "no GPU is visible"
        raise ConfigError(
            f"--device (agent.device)={device!r} is invalid here: {why}; allowed cpu (or run "
            "the learner on a machine with CUDA: deploy/README.md)"
        )


def check_fail_schedule(cfg: RunConfig) -> None:
    """The full check of evaluator.fail_schedule (the config checks its syntax only)."""
    from mvd.failures import check_schedule_cameras, parse_schedule

    try:
        check_schedule_cameras(parse_schedule(cfg.evaluator.fail_schedule), train_cameras(cfg))
    except ValueError as e:
        raise ConfigError(f"--fail (evaluator.fail_schedule) is invalid: {e}") from None


def fails_nothing(schedule: str, cams: tuple[str, ...]) -> bool:
    """A fixed schedule under which no camera of `cams` ever stops (it names only other cameras,
    or all of the set's: mvd/failures.py never removes the last camera)."""
    from mvd.failures import parse_schedule

    parsed = parse_schedule(schedule)
    if not parsed.text or parsed.text.startswith("random:"):
        return False
    return all(len(a) == len(cams) for a in parsed.timeline(cams, steps=10_000, episode=0))


def check_fail_leaves_camera(schedule: str, *sets: tuple[str, ...]) -> None:
    """Refuse a schedule that would report a failure that never happens in any of `sets`."""
    if sets and all(fails_nothing(schedule, cams) for cams in sets):
        shown = " | ".join(",".join(c) for c in sets)
        raise ConfigError(
            f"--fail={schedule!r} is invalid with cameras {shown}: no camera of the set ever "
            "stops under it (the last camera is never removed, cameras outside the set are "
            "ignored: mvd/failures.py); allowed a schedule that fails some but not all of them"
        )
