"""The Slurm recipe, for real (issue 34): a one-node cluster of Slurm's own daemons
(tests/slurm_cluster.py) runs deploy/slurm/mvd-cluster.sbatch with the smoke preset: the
learner, 2 actors and an evaluator per camera set as job steps over Zenoh on loopback. A job
runs its run to the end; a cancelled job leaves a run that the next submission resumes.
Skipped, with the reason, where slurm-wlm and munge are not installed (.ci/run installs them)."""

from __future__ import annotations

import csv
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from cluster_helpers import free_port
from slurm_cluster import SlurmCluster, missing, slurm_cluster

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "deploy" / "slurm" / "mvd-cluster.sbatch"
SMOKE = ("--preset", "smoke", "--utd", "0.25")  # learner-bound smoke runs: tests/cluster_helpers

pytestmark = pytest.mark.skipif(missing() is not None, reason=str(missing()))


@pytest.fixture(scope="module")
def slurm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SlurmCluster]:
    with slurm_cluster(tmp_path_factory.mktemp("slurm")) as cluster:
        yield cluster


def submit(slurm: SlurmCluster, workdir: Path, run: str, *args: str) -> str:
    """sbatch the recipe in `workdir` (its runs/ is the run folder), loopback only."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {
        **slurm.env,
        "MVD_CLUSTER": str(Path(sys.executable).parent / "mvd-cluster"),
        "MVD_RUN": run,
        "MVD_LISTEN": endpoint,
        "MVD_CONNECT": endpoint,
    }
    r = subprocess.run(
        ["sbatch", "--parsable", f"--chdir={workdir}", str(SCRIPT), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().split(";")[0]


def rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def output(workdir: Path, job: str) -> str:
    path = workdir / f"mvd-cluster-{job}.out"
    return path.read_text() if path.is_file() else ""


def test_a_job_runs_the_whole_run_as_steps(slurm: SlurmCluster, tmp_path: Path) -> None:
    job = submit(slurm, tmp_path, "whole", *SMOKE, "--steps", "400")
    assert slurm.wait_gone(job, 150), f"job {job} still queued:\n{output(tmp_path, job)[-3000:]}"
    state = slurm.job_state(job)
    log = output(tmp_path, job)
    assert (state.get("JobState"), state.get("ExitCode")) == ("COMPLETED", "0:0"), log[-3000:]
    folder = tmp_path / "runs" / "whole"
    assert int(rows(folder / "progress.csv")[-1]["env_steps"]) >= 400
    evals = rows(folder / "eval.csv")
    last = {r["camera_set"]: int(r["env_step"]) for r in evals}
    assert set(last) == {"all", "cam_a", "cam_b"}, evals  # one evaluator step per camera set
    assert min(last.values()) >= 400  # each did its final evaluation
    assert list((folder / "checkpoints").glob("learner-*.pt"))
    assert "learner exited with 0" in log
    assert slurm.queue() == []


def test_a_cancelled_job_leaves_a_run_that_the_next_one_resumes(
    slurm: SlurmCluster, tmp_path: Path
) -> None:
    from deploy.runs import resume_point

    folder = tmp_path / "runs" / "cancel"
    job = submit(slurm, tmp_path, "cancel", *SMOKE, "--steps", "200000")
    end = time.monotonic() + 120
    while time.monotonic() < end:
        progress = rows(folder / "progress.csv")
        if progress and int(progress[-1]["env_steps"]) >= 1500:
            break
        time.sleep(1.0)
    else:
        pytest.fail(f"no progress to 1,500 env steps:\n{output(tmp_path, job)[-3000:]}")
    assert slurm.run("scancel", job).returncode == 0
    assert slurm.wait_gone(job, 60), "scancel did not end the job in 60 s"
    assert slurm.job_state(job).get("JobState") == "CANCELLED"
    point = resume_point(folder)  # the learner checkpointed on its SIGTERM
    assert point is not None and point.env_steps >= 1500, output(tmp_path, job)[-3000:]

    again = submit(slurm, tmp_path, "cancel")  # the same run: no options, its saved config
    end = time.monotonic() + 120
    while time.monotonic() < end:
        progress = rows(folder / "progress.csv")
        if progress and int(progress[-1]["env_steps"]) > point.env_steps + 200:
            break
        time.sleep(1.0)
    else:
        pytest.fail(f"the resubmitted job did not go on:\n{output(tmp_path, again)[-3000:]}")
    log = output(tmp_path, again)
    assert f"from checkpoint {point.updates}" in log, log[-3000:]
    assert slurm.run("scancel", again).returncode == 0
    assert slurm.wait_gone(again, 60)
    assert slurm.queue() == []
