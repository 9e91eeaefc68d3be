"""The CLI as a user runs it: the installed console script in real subprocesses (the top-level
help, one bad value, the presets), and the same app in this process for the rest (what is
printed and the exit status are the same; a subprocess per help page only costs start-up)."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest
from cluster_helpers import EXE, cli_here

ROOT = Path(__file__).resolve().parents[1]

SUBCOMMANDS = [
    "up",
    "learner",
    "actor",
    "evaluate",
    "serve",
    "serial",
    "status",
    "router",
    "plot",
    "saliency",
    "sweep",
    "presets",
    "envs",
    "config",
    "study",
    "export",
    "video",
    "prepare",
]


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=timeout)


def test_top_level_help_lists_the_subcommands() -> None:
    out = run("--help")
    assert out.returncode == 0
    for cmd in SUBCOMMANDS:
        assert cmd in out.stdout


@pytest.mark.parametrize("cmd", SUBCOMMANDS)
def test_every_subcommand_has_help(cmd: str) -> None:
    out = cli_here(cmd, "--help")
    assert out.returncode == 0, out.stderr
    assert "Usage" in out.stdout
    assert "<bool>" not in out.stdout  # a flag takes no value, and its help shows none


def test_help_text_comes_from_the_config_docstrings() -> None:
    out = cli_here("up", "--help")
    assert "Actor processes (one env each)" in out.stdout


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["up", "--method", "nope"], "--method"),
        (["up", "--actors", "many"], "--actors"),
        (["up", "--preset", "atari"], "--preset"),
        (["serial", "--cameras", "bogus"], "--cameras"),
        (["up", "--set", "agent.lr=-1"], "agent.lr"),
    ],
)
def test_bad_values_exit_2_with_one_line(args: list[str], option: str) -> None:
    out = run(*args) if args[0] == "serial" else cli_here(*args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert option in lines[0] and "Traceback" not in out.stderr


def test_presets_prints_key_values() -> None:
    out = run("presets")
    assert out.returncode == 0
    for text in ("panda-reach", "metaworld-soccer", "third_person_front", "250,000", "drq"):
        assert text in out.stdout


def test_help_texts_name_defaults_and_the_right_files() -> None:
    """Issue 16's list: defaults in --help, --fail points at mvd/failures.py, --run names the
    real runs folder, status has --runs-dir, no 'AMX on this CPU'."""
    up = cli_here("up", "--help").stdout
    flat = " ".join(up.replace("│", " ").split())
    assert "(default: the preset's: 2)" in flat  # --actors (panda-reach's and smoke's)
    assert "(default: the preset's: panda-reach 250,000, smoke 400)" in flat  # --steps
    assert "mvd/failures.py" in flat and "actors/failures.py" not in flat
    assert "AMX on this CPU" not in flat
    assert "<runs-dir>/<run>/" in flat and "runs/<run_id>/" not in flat
    assert "--runs-dir" in cli_here("status", "--help").stdout
    serve = cli_here("serve", "--help").stdout
    assert "same frames give the same action" in " ".join(serve.split())


@pytest.mark.parametrize("suffix", [".toml", ".yaml", ".json"])
def test_config_out_writes_its_suffix_and_config_reads_it_back(tmp_path: Path, suffix: str) -> None:
    """`config --out X` writes X's format (it wrote JSON into any name: a .toml then failed
    to load) and `--config X` gives the same config back."""
    out = tmp_path / f"c{suffix}"
    sets = ("--set", "agent.lr=0.002", "--set", "agent.method=single", "--set", "env.cameras=cam_b")
    first = cli_here("config", "--preset", "smoke", *sets, "--out", str(out))
    assert first.returncode == 0, first.stderr
    if suffix == ".toml":
        assert 'task = "smoke"' in out.read_text()
    again = cli_here("config", "--preset", "smoke", "--config", str(out))
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout) == json.loads(first.stdout)
    assert json.loads(again.stdout)["agent"]["lr"] == 0.002
    bad = cli_here("config", "--out", str(tmp_path / "c.txt"))
    assert bad.returncode == 2 and "allowed suffixes .toml, .yaml, .yml, .json" in bad.stderr


def test_dash_h_and_version() -> None:
    """`-h` is `--help` on the app and on every command; `--version` prints the version."""
    for args in (("-h",), ("up", "-h"), ("study", "run", "-h")):
        out = cli_here(*args)
        assert out.returncode == 0 and "Usage: mvd-cluster" in out.stdout, (args, out.stderr)
    v = cli_here("--version")
    assert v.returncode == 0 and v.stdout.startswith("mvd-cluster "), v.stdout


def test_evaluate_with_nothing_to_evaluate_names_both_ways() -> None:
    out = cli_here("evaluate")
    assert out.returncode == 2, out.stderr
    assert "--run RUN" in out.stderr and "--checkpoint PATH" in out.stderr, out.stderr


def every_command() -> list[Any]:
    """Every command and subcommand of the CLI (click objects), the top level first."""
    import typer.main
    from typer._click import Context

    from deploy.cli import app

    out, stack = [], [typer.main.get_command(app)]
    while stack:
        cmd = stack.pop()
        out.append(cmd)
        if hasattr(cmd, "list_commands"):
            ctx = Context(cmd)
            stack += [cmd.get_command(ctx, n) for n in cmd.list_commands(ctx)]  # type: ignore[attr-defined]
    return out


def every_option() -> set[str]:
    """Every --option of every command and subcommand of the CLI."""
    return {o for cmd in every_command() for p in cmd.params for o in p.opts if o.startswith("--")}


def test_help_texts_print_whole() -> None:
    """--help renders texts as rich markup: "[requires]" in a help text printed as nothing
    (`study run` said "the first whose  this machine meets"). No help text may hold markup."""
    from rich.text import Text

    texts = [
        (cmd.name, name, inspect.cleandoc(text))
        for cmd in every_command()
        for name, text in [
            ("help", cmd.help),
            *((p.name, getattr(p, "help", None)) for p in cmd.params),
        ]
        if text
    ]
    assert len(texts) > 100  # every command's, every option's
    eaten = [(c, n, t) for c, n, t in texts if Text.from_markup(t).plain != t]
    assert not eaten, eaten


def test_every_option_an_error_names_exists() -> None:
    """A config error names the option of its field (`options.explain`): each one must be an
    option a command has, not a flag nobody can type."""
    from deploy.options import OPTION_FIELDS

    named = {"--" + k.replace("_", "-") for k in OPTION_FIELDS}
    assert named - every_option() == set()


@pytest.mark.parametrize(
    ("args", "hint"),
    [
        (["config", "--preset", "smoek"], "(did you mean 'smoke'?)"),
        (["config", "--set", "agent.batchsize=3"], "(did you mean 'agent.batch_size'?)"),
        (["config", "--set", "agent.image_size=32"], "(did you mean 'env.image_size'?)"),
        (["config", "--set", "env.task=panda-rech"], "panda-reach"),
        (["sweep", "--tasks", "panda-rech", "--dry-run"], "(did you mean 'panda-reach'?)"),
    ],
)
def test_a_mistyped_name_gets_the_closest_one(args: list[str], hint: str) -> None:
    r = cli_here(*args)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and hint in r.stderr, r.stderr


def test_a_mistyped_camera_gets_the_closest_one() -> None:
    from mvd.config import ConfigError, preset

    with pytest.raises(ConfigError, match=r"first_persn .*\(did you mean 'first_person'\?\)"):
        preset("panda-reach", env={"cameras": ["first_persn"]})


def test_cuda_is_refused_at_once_where_torch_has_none() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    for cmd in (
        ["up", "--preset", "smoke", "--steps", "10"],
        ["serial", "--steps", "10", "--set"],
        ["learner", "--preset", "smoke"],
    ):
        device = ["agent.device=cuda"] if cmd[-1] == "--set" else ["--device", "cuda"]
        r = cli_here(*cmd, *device, "--runs-dir", "/nonexistent/runs")
        assert r.returncode == 2, (cmd, r.stderr)
        assert "(agent.device)='cuda' is invalid here" in r.stderr, r.stderr
        assert "allowed cpu" in r.stderr


def test_docs_config_md_is_what_config_fields_prints() -> None:
    r = cli_here("config", "--fields")
    assert r.returncode == 0
    assert (ROOT / "docs" / "config.md").read_text() == r.stdout, (
        "run `mvd-cluster config --fields > docs/config.md`"
    )
    from mvd.config import config_fields

    names = [f.name for f in config_fields()]
    assert len(names) == len(set(names)) > 60
    for name in ("agent.mvd.variant", "env.image_size", "learner.updates_per_step"):
        assert f"| `{name}` |" in r.stdout


def test_config_builds_as_up_does_each_layer_over_the_one_before(tmp_path: Path) -> None:
    """preset < --config file < --set < named options, the order --help and docs/config.md state."""
    file = tmp_path / "c.toml"
    file.write_text("total_steps = 111\n[agent]\nbatch_size = 48\n[env]\nimage_size = 24\n")
    r = cli_here(
        "config",
        "--preset",
        "smoke",
        "--config",
        str(file),
        "--set",
        "total_steps=222",
        "--set",
        "agent.batch_size=40",
        "--steps",
        "333",
        "--method",
        "single",
        "--cameras",
        "cam_a",
    )
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)
    assert cfg["total_steps"] == 333  # the option over --set over the file
    assert cfg["agent"]["batch_size"] == 40  # --set over the file
    assert cfg["env"]["image_size"] == 24  # the file over the preset
    assert (cfg["agent"]["method"], cfg["env"]["cameras"]) == ("single", ["cam_a"])


def test_one_camera_set_grammar_a_plus_b_everywhere(tmp_path: Path) -> None:
    """A set is a+b, sets are separated by ',' (mvd.config.CAMERA_SETS); a one-set option reads
    the older a,b and says what it read."""
    for args in (
        ["--cameras", "first_person+third_person_side"],
        ["--set", "env.cameras=first_person+third_person_side"],
    ):
        r = cli_here("config", *args)
        assert r.returncode == 0 and "note:" not in r.stderr, r.stderr
        assert json.loads(r.stdout)["env"]["cameras"] == ["first_person", "third_person_side"]
    old = cli_here("config", "--cameras", "first_person,third_person_side")
    assert json.loads(old.stdout)["env"]["cameras"] == ["first_person", "third_person_side"]
    assert "a camera set is written first_person+third_person_side" in old.stderr
    toml = tmp_path / "c.toml"
    toml.write_text('[evaluator]\ncamera_sets = ["all", "first_person+third_person_side"]\n')
    r = cli_here("config", "--config", str(toml))
    assert json.loads(r.stdout)["evaluator"]["camera_sets"] == [
        "all",
        "first_person+third_person_side",
    ]
    bad = cli_here("config", "--cameras", "first_person+thrid_person_side")
    assert bad.returncode == 2 and "did you mean 'third_person_side'" in bad.stderr


def test_shell_completion_is_there() -> None:
    """`--install-completion` / `--show-completion` (they detect the shell from the process
    tree, so under make's sh they say 'not supported'); the completion itself: bash's."""
    assert "--install-completion" in run("--help").stdout
    r = subprocess.run(
        [str(EXE)],
        env={
            **os.environ,
            "_MVD_CLUSTER_COMPLETE": "complete_bash",
            "COMP_WORDS": "mvd-cluster pre",
            "COMP_CWORD": "1",
        },
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert {"prepare", "presets"} <= set(r.stdout.split()), r.stdout


def test_status_help_says_the_run_is_joined_and_no_absolute_path() -> None:
    out = cli_here("status", "--help").stdout
    assert "The run to join" in out and "<preset>-<date>-<time>" not in out
    assert str(Path.cwd()) not in cli_here("up", "--help").stdout
