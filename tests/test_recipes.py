"""The engine recipes (deploy/recipes.py, issue 34): the committed files are the generator's
output, every command line in them parses with the CLI, the image installs what the project
names, and `actor --index auto` finds each engine's copy number. Slurm runs for real in
tests/test_slurm.py; Docker and Kubernetes do not run on these machines."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest
import typer.main
import yaml
from cluster_helpers import cli_here

from deploy import recipes
from deploy.placement import actor_index

ROOT = Path(__file__).resolve().parents[1]


def parse(argv: list[str]) -> None:
    """Parse `mvd-cluster ARGV` with the CLI, running nothing: a UsageError (unknown option, a
    value of the wrong type, a missing argument) fails the test."""
    from typer._click import Context

    from deploy.cli import app

    group = typer.main.get_command(app)
    ctx = Context(group, info_name="mvd-cluster")
    command = group.get_command(ctx, argv[0])  # type: ignore[attr-defined]
    assert command is not None, f"no command {argv[0]!r}: {shlex.join(argv)}"
    command.make_context(argv[0], list(argv[1:]), parent=ctx)


def test_committed_recipes_are_the_generators_output() -> None:
    assert recipes.differing() == [], "run `python -m deploy.recipes` and commit"


def test_a_command_line_with_a_wrong_option_does_not_parse() -> None:
    """The check below can fail: a misspelt option or a word for an integer is refused."""
    from typer._click.exceptions import UsageError

    with pytest.raises(UsageError):
        parse(["actor", "--indx", "0"])
    with pytest.raises(UsageError):
        parse(["prepare", "--run", "x", "--actors", "two"])
    parse(["actor", "--index", "auto", "--run", "x", "--connect", "tcp/127.0.0.1:7447"])


def compose_value(text: str) -> str:
    """Compose's interpolation with every variable unset: ${VAR:-default} -> default."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)


def test_compose_runs_only_mvd_cluster_command_lines() -> None:
    doc = yaml.safe_load((ROOT / "deploy/compose.yaml").read_text())
    services = doc["services"]
    assert {"prepare", "learner", "actor"} <= set(services)
    evaluators = [n for n in services if n.startswith("evaluator-")]
    assert len(evaluators) == 4  # all cameras, and each of panda-reach's three alone
    for name, svc in services.items():
        entry = [compose_value(w) for w in svc.get("entrypoint", ["mvd-cluster"])]
        assert entry[0] == "mvd-cluster", name
        argv = [*entry[1:], *(compose_value(w) for w in svc["command"])]
        if name == "prepare":
            argv += ["--preset", "smoke"]  # what `docker compose run --rm prepare ARGS` adds
        parse(argv)
    assert "--index" in services["actor"]["command"]
    assert services["actor"]["command"][services["actor"]["command"].index("--index") + 1] == (
        "auto"
    )
    # the learner is where the others connect; the actors read only config and credentials
    for name in ["actor", *evaluators]:
        cmd = services[name]["command"]
        assert cmd[cmd.index("--connect") + 1] == f"tcp/learner:{recipes.PORT}"
    assert "volumes" not in services["actor"]
    files = {s["target"] for s in services["actor"]["secrets"]}
    assert files == {"/run/mvd-access/access.json", "/run/mvd-access/credentials.txt"}


def test_kubernetes_manifests_run_only_mvd_cluster_command_lines() -> None:
    kinds: dict[str, str] = {}
    for path in sorted((ROOT / "deploy/k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            kinds[doc["metadata"]["name"] if "metadata" in doc else path.name] = doc["kind"]
            if doc["kind"] not in ("StatefulSet", "Deployment"):
                continue
            (container,) = doc["spec"]["template"]["spec"]["containers"]
            assert container["image"] == recipes.IMAGE
            env = {e["name"] for e in container["env"]}
            argv = [re.sub(r"\$\(([A-Z_]+)\)", "demo", w) for w in container["args"]]
            used = {m for w in container["args"] for m in re.findall(r"\$\(([A-Z_]+)\)", w)}
            assert used <= env, f"{doc['metadata']['name']}: $(VAR) of no env entry"
            parse(argv)
            labels = doc["spec"]["template"]["metadata"]["labels"]
            assert doc["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert kinds["mvd-learner"] == "StatefulSet" and kinds["mvd-actor"] == "StatefulSet"
    assert sum(k == "Deployment" for k in kinds.values()) == 4
    kustom = yaml.safe_load((ROOT / "deploy/k8s/kustomization.yaml").read_text())
    assert sorted(kustom["resources"]) == ["actors.yaml", "evaluators.yaml", "learner.yaml"]


SAMPLE = {
    "RUN": "demo",
    "RUNS": "/shared/runs",
    "ACTORS": "2",
    "LISTEN": "tcp/0.0.0.0:27447",
    "CONNECT": "tcp/node1:27447",
}
ARRAYS = {
    "SEED_ARGS": ["--seed", "3"],
    "CAMS": ["--cameras", "first_person"],
    "@": ["--preset", "smoke"],
}


def sbatch_commands() -> list[list[str]]:
    """The mvd-cluster command lines of the batch script, its variables set to sample values."""
    out = []
    text = (ROOT / "deploy/slurm/mvd-cluster.sbatch").read_text()
    for line in text.splitlines():
        if '"${MVD[@]}"' not in line or line.lstrip().startswith("#"):
            continue
        tail = line.split('"${MVD[@]}"', 1)[1].split(")")[0].rstrip(" &")
        argv: list[str] = []
        for word in shlex.split(tail):
            m = re.fullmatch(r"\$\{?([A-Z_]+|@)(\[@\])?\}?", word)
            if m and m.group(1) in ARRAYS:
                argv += ARRAYS[m.group(1)]
            else:
                argv.append(re.sub(r"\$([A-Z_]+)", lambda v: SAMPLE[v.group(1)], word))
        out.append(argv)
    return out


def test_the_batch_script_runs_only_mvd_cluster_command_lines() -> None:
    commands = sbatch_commands()
    assert [c[0] for c in commands] == ["prepare", "learner", "actor", "evaluate"]
    for argv in commands:
        parse(argv)
    text = (ROOT / "deploy/slurm/mvd-cluster.sbatch").read_text()
    assert "SLURM_ARRAY_TASK_ID" in text and "--signal=TERM@" in text


def test_the_image_installs_what_the_project_names() -> None:
    text = (ROOT / "deploy/Dockerfile").read_text()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    for package in (p.rstrip("*") for p in include):
        assert f"COPY {package}/ {package}/" in text, package
    extras = [e for e in project["project"]["optional-dependencies"] if e != "dev"]
    assert f'pip install ".[{",".join(extras)}]"' in text
    makefile = (ROOT / "Makefile").read_text()
    torch_pin = re.search(r"pip install -q (torch==\S+)", makefile)
    assert torch_pin is not None and f"pip install {torch_pin.group(1)} " in text
    python = re.search(r"ARG PYTHON_IMAGE=python:(\d+\.\d+)", text)
    assert python is not None and python.group(1) == "3.11"  # requires-python ">=3.11,<3.12"
    assert project["project"]["requires-python"] == ">=3.11,<3.12"
    assert 'ENTRYPOINT ["mvd-cluster"]' in text and "USER mvd" in text
    for package in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libosmesa6"):
        assert package in text and package in makefile  # check-render names them too


def test_index_auto_takes_each_engines_copy_number() -> None:
    def nowhere() -> str | None:
        return None

    assert actor_index("3") == 3
    for bad in ("-1", "x", "1.5", ""):
        with pytest.raises(ValueError, match="allowed an integer >= 0, or auto"):
            actor_index(bad)
    env_order = {"MVD_ACTOR_INDEX": "5", "SLURM_PROCID": "1"}
    assert actor_index("auto", env_order, "node7", nowhere) == 5
    assert actor_index("auto", {"SLURM_PROCID": "1"}, "node7", nowhere) == 1
    assert actor_index("auto", {"JOB_COMPLETION_INDEX": "4"}, "x", nowhere) == 4
    with pytest.raises(ValueError, match="SLURM_PROCID='a'"):
        actor_index("auto", {"SLURM_PROCID": "a"}, "node7", nowhere)
    assert actor_index("auto", {}, "mvd-actor-0", nowhere) == 0  # a StatefulSet pod: 0-based
    assert actor_index("auto", {}, "mvd-actor-12", nowhere) == 12
    # a Compose container: its host name is its id; its address names it, 1-based
    assert actor_index("auto", {}, "3f2a9c1d7e4b", lambda: "mvd-cluster-actor-1.net") == 0
    assert actor_index("auto", {}, "3f2a9c1d7e4b", lambda: "proj_actor_3") == 2
    with pytest.raises(ValueError, match="give --index K"):
        actor_index("auto", {}, "3f2a9c1d7e4b", lambda: "3f2a9c1d7e4b.net")
    with pytest.raises(ValueError, match="give --index K"):
        actor_index("auto", {}, "laptop", nowhere)


def test_actor_index_errors_are_usage_errors() -> None:
    r = cli_here("actor", "--index", "minus-one", "--preset", "smoke")
    assert r.returncode == 2 and "--index='minus-one' is invalid" in r.stderr


def test_prepare_writes_a_run_folder_and_says_how_to_start_its_roles(tmp_path: Path) -> None:
    runs = str(tmp_path / "runs")
    r = cli_here(
        "prepare",
        "--run",
        "r1",
        "--runs-dir",
        runs,
        "--preset",
        "smoke",
        "--actors",
        "3",
        "--steps",
        "500",
    )
    assert r.returncode == 0, r.stderr
    folder = tmp_path / "runs" / "r1"
    config = yaml.safe_load((folder / "config.json").read_text())
    assert config["total_steps"] == 500 and config["actor"]["num_actors"] == 3
    manifest = yaml.safe_load((folder / "access" / "access.json").read_text())
    users = set(manifest["users"])
    assert {"actor-actor0", "actor-actor1", "actor-actor2"} <= users
    assert (folder / "access").stat().st_mode & 0o077 == 0
    lines = r.stdout.splitlines()
    assert sum(line.startswith("actor ") for line in lines) == 3
    for line in lines:  # "role:  MVD_ACCESS_DIR=... mvd-cluster ARGS"
        argv = shlex.split(line.split("mvd-cluster ", 1)[1])
        parse(argv)
    # again: the run keeps its config (and passwords); the options are checked against it
    again = cli_here("prepare", "--run", "r1", "--runs-dir", runs, "--print", "camera-sets")
    assert again.returncode == 0, again.stderr
    assert again.stdout.split() == ["all", "cam_a", "cam_b"]
    assert yaml.safe_load((folder / "access" / "access.json").read_text()) == manifest
    refused = cli_here("prepare", "--run", "r1", "--runs-dir", runs, "--preset", "panda-reach")
    assert refused.returncode == 2 and "panda-reach" in refused.stderr
    bad = cli_here("prepare", "--run", "r1", "--runs-dir", runs, "--print", "everything")
    assert bad.returncode == 2 and "allowed commands, camera-sets" in bad.stderr
    missing = cli_here("prepare", "--preset", "smoke")
    assert missing.returncode == 2 and "--run is missing" in missing.stderr


def test_study_run_slurm_prints_an_sbatch_line_per_run_to_do(tmp_path: Path) -> None:
    study = str(ROOT / "studies" / "panda-reach-32px.toml")
    dirs = ["--state-dir", str(tmp_path / "state"), "--results-dir", str(tmp_path / "res")]
    r = cli_here("study", "run", study, "--slurm", *dirs)
    assert r.returncode == 0, r.stderr
    jobs = [line for line in r.stdout.splitlines() if " sbatch " in line]
    assert [j.split()[0] for j in jobs] == [
        "MVD_RUN=panda-reach-single-first_person-s0",
        "MVD_RUN=panda-reach-mvd-s0",
    ]  # the rest waits on these two (the study's order and its extension rule)
    for job in jobs:
        words = shlex.split(job)
        script = words.index("deploy/slurm/mvd-cluster.sbatch")
        assert (ROOT / words[script]).is_file()
        parse(["prepare", "--run", "x", *words[script + 1 :]])  # the script passes "$@" on
        assert "MVD_ACTORS=1" in words and f"MVD_RUNS_DIR={tmp_path / 'state' / 'runs'}" in words
