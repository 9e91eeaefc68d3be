"""A one-node Slurm cluster of real daemons (munged, slurmctld, slurmd) in a temporary folder,
for tests/test_slurm.py: Debian's slurm-wlm and munge (`.ci/run` installs them), run as root,
with their own key, socket, ports, state and logs, so nothing of the machine's is touched and
two clusters never share anything. `ProctrackType=proctrack/linuxproc`, `TaskPlugin=task/none`:
no cgroups needed. Stopped (every daemon, within seconds) when the context ends."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "scontrol", "srun")


def missing() -> str | None:
    """Why no Slurm cluster can start here (None: it can)."""
    absent = [d for d in DAEMONS if shutil.which(d) is None and not Path(f"/usr/sbin/{d}").exists()]
    if absent:
        return (
            f"Slurm is not installed ({', '.join(absent)} missing: apt-get install slurm-wlm munge)"
        )
    if os.geteuid() != 0:
        return "slurmd must run as root here"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _binary(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


@dataclass
class SlurmCluster:
    folder: Path
    env: dict[str, str]
    """The environment of every Slurm command of this cluster (SLURM_CONF)."""

    def run(self, *argv: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(argv, env=self.env, capture_output=True, text=True, timeout=timeout)

    def queue(self) -> list[str]:
        """Job ids still pending or running."""
        r = self.run("squeue", "-h", "-o", "%i")
        return r.stdout.split()

    def job_state(self, job: str) -> dict[str, str]:
        """`scontrol show job` as key=value pairs (JobState, ExitCode, ...)."""
        text = self.run("scontrol", "-o", "show", "job", job).stdout
        return dict(w.split("=", 1) for w in text.split() if "=" in w)

    def wait_gone(self, job: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if job not in self.queue():
                return True
            time.sleep(1.0)
        return False


CONF = """\
ClusterName=mvdtest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={folder}/munge.sock
SlurmUser=root
SlurmdUser=root
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
KillWait=30
MinJobAge=600
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=4000 State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
"""


@contextlib.contextmanager
def slurm_cluster(folder: Path, ready_s: float = 30.0) -> Iterator[SlurmCluster]:
    """Start munged, slurmctld and slurmd under `folder`; yield once `sinfo` shows the node idle."""
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o755)  # munged refuses a socket folder that others may write
    for sub in ("state", "spool"):
        (folder / sub).mkdir(exist_ok=True)
    key = folder / "munge.key"
    key.write_bytes(os.urandom(1024))
    os.chmod(key, 0o600)
    host = socket.gethostname().split(".")[0]
    conf = folder / "slurm.conf"
    conf.write_text(
        CONF.format(
            host=host,
            folder=folder,
            ctld_port=_free_port(),
            slurmd_port=_free_port(),
            cpus=os.cpu_count() or 2,
        )
    )
    env = {**os.environ, "SLURM_CONF": str(conf)}
    started: list[Path] = []
    try:
        subprocess.run(
            [
                _binary("munged"),
                "--force",
                f"--socket={folder}/munge.sock",
                f"--key-file={key}",
                f"--log-file={folder}/munged.log",
                f"--pid-file={folder}/munged.pid",
                f"--seed-file={folder}/munged.seed",
            ],
            check=True,
            env=env,
            timeout=20,
            capture_output=True,
        )
        started.append(folder / "munged.pid")
        subprocess.run([_binary("slurmctld"), "-f", str(conf)], check=True, env=env, timeout=20)
        started.append(folder / "slurmctld.pid")
        subprocess.run(
            [_binary("slurmd"), "-f", str(conf), "-N", host], check=True, env=env, timeout=20
        )
        started.append(folder / "slurmd.pid")
        cluster = SlurmCluster(folder, env)
        end = time.monotonic() + ready_s
        while "idle" not in cluster.run("sinfo", "-h", "-o", "%T").stdout:
            if time.monotonic() > end:
                logs = {p.name: p.read_text()[-2000:] for p in folder.glob("*.log")}
                raise RuntimeError(f"the Slurm node did not come up in {ready_s} s: {logs}")
            time.sleep(0.5)
        yield cluster
    finally:
        for job in SlurmCluster(folder, env).queue() if started else []:
            subprocess.run(["scancel", job], env=env, timeout=10, check=False)
        for pidfile in reversed(started):
            _stop(pidfile)


def _stop(pidfile: Path, timeout: float = 15.0) -> None:
    """SIGTERM the daemon of `pidfile`, SIGKILL it if it has not gone by `timeout`."""
    for _ in range(20):  # a daemon writes its pid file just after it forks
        if pidfile.is_file() and pidfile.read_text().strip():
            break
        time.sleep(0.1)
    try:
        pid = int(pidfile.read_text().strip())
    except (OSError, ValueError):
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
        end = time.monotonic() + timeout
        while time.monotonic() < end and _alive(pid):
            time.sleep(0.2)
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """Running (a zombie that no init has reaped yet counts as gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status
