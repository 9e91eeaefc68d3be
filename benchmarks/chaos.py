"""A chaos schedule (issue 35): one long smoke run and a seeded schedule of faults, one every
`--mean-gap-s` on average, then the ledger:

- env steps produced (the actors' heartbeats, per process) vs ingested (the learner's) vs lost,
  the learner's sequence gaps and every drop counter with its reason;
- every checkpoint readable (`mvd.checkpoint.check_readable`);
- the RSS of every role flat: its largest in the run's last quarter over its largest in the
  second quarter (restarted processes count under their role);
- the evaluation schedule intact: the all-camera evaluator's env steps never further apart than
  two evaluation intervals (a killed evaluator misses at most one).

`--hosts 1`: `up --actors 2 --evaluators all` on this host (the faults suite's `Cluster`, `up`'s
supervisor restarts); faults: SIGKILL, SIGTERM, or SIGSTOP for 5-15 s of the learner, either
actor or the evaluator. `--hosts 2` (root: network namespaces): the run as an engine deploys it
(`prepare`, then `learner` on host A, both actors and the evaluator on host B, the run folder on
a tmpfs both see; the harness is the engine's restart policy), and the faults add partitions
(the link down 20-120 s), a full disk (15-40 s) and a host restart (every process of host A or
B SIGKILLed, the host off the network 10-30 s, then its processes start again).

    .venv/bin/python benchmarks/chaos.py --minutes 120 --seed 0 --write     # BENCHMARKS.md
    .venv/bin/python benchmarks/chaos.py --minutes 2.5 --seed 605 --mean-gap-s 5  # the test
Prints JSON (the result) last; `--write` puts a section into BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_section  # noqa: E402
from benchmarks.faults import EXE, Cluster, fill_disk  # noqa: E402
from benchmarks.netns import A_IP, Hosts  # noqa: E402

SECTION = "## Chaos schedule (benchmarks/chaos.py, issue 35)"
ROLES = ("learner", "actor0", "actor1", "evaluator")
SIGNALS = ("SIGKILL", "SIGTERM", "SIGSTOP")
EVAL_EVERY = 200  # the smoke preset's
CHUNK_STEPS = 10  # the smoke preset's actor.chunk_steps
HOST_OF = {"learner": "A", "actor0": "B", "actor1": "B", "evaluator": "B"}
DISK_MB = 128
RUN = "chaos"


@dataclass(frozen=True)
class Fault:
    at_s: float
    target: str
    """A role (the signals), a host "A"/"B" (host-restart), or "" (partition, disk-full)."""
    fault: str
    """SIGKILL, SIGTERM, SIGSTOP, partition, disk-full or host-restart."""
    dur_s: float
    """How long: stopped, partitioned, the disk full, the host off the network."""


def schedule(seed: int, minutes: float, mean_gap_s: float, hosts: int = 1) -> list[Fault]:
    """Faults from 20 s in until a minute before the end, exponential gaps (seeded). One host:
    the signals only (the draws of the runs in BENCHMARKS.md); two: every kind."""
    rng = random.Random(seed)
    out, t = [], 20.0
    while t < minutes * 60 - 60:
        if hosts == 1:
            role, sig = rng.choice(ROLES), rng.choice(SIGNALS)
            out.append(Fault(round(t, 1), role, sig, round(rng.uniform(5, 15), 1)))
        else:
            kind = rng.choices(
                (*SIGNALS, "partition", "disk-full", "host-restart"),
                weights=(1, 1, 1, 0.7, 0.4, 0.5),
            )[0]
            if kind in SIGNALS:
                f = Fault(round(t, 1), rng.choice(ROLES), kind, round(rng.uniform(5, 15), 1))
            elif kind == "partition":
                f = Fault(round(t, 1), "", kind, round(rng.uniform(20, 120), 1))
            elif kind == "disk-full":
                f = Fault(round(t, 1), "", kind, round(rng.uniform(15, 40), 1))
            else:
                f = Fault(round(t, 1), rng.choice("AB"), kind, round(rng.uniform(10, 30), 1))
            out.append(f)
        t += rng.expovariate(1.0 / mean_gap_s)
    return out


@dataclass
class Outcome:
    minutes: float
    seed: int
    hosts: int = 1
    faults: list[dict[str, object]] = field(default_factory=list)
    injected: int = 0
    kinds: dict[str, int] = field(default_factory=dict)
    produced: int = 0
    ingested: int = 0
    lost: int = 0
    seq_gaps: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    """Every nonzero drop counter: the learner's (its checkpoint) and the actors' outboxes."""
    actor_processes: int = 0
    """Actor processes that ran (and ended): each ends with an unfinished chunk, never sent."""
    lost_bound: int = 0
    """actor_processes x (chunk_steps - 1): what unfinished chunks can hold."""
    restarts: int = 0
    checkpoints: int = 0
    unreadable: int = 0
    rss_ratio: dict[str, float] = field(default_factory=dict)
    max_eval_gap: int = 0
    said: dict[str, int] = field(default_factory=dict)
    """How often the processes said what the faults were: partitioned, back, disk full."""
    exit: int | None = None


def rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


# -- two hosts: the run as an engine deploys it ------------------------------------------------


class TwoHosts:
    """`prepare`, then the learner on host A, actors 0 and 1 and the all-camera evaluator on
    host B (network namespaces joined by a veth pair), the run folder on a tmpfs of DISK_MB both
    see (shared storage, and a disk that can fill; the actors' spool is on host B's own disk,
    `actor.spool_dir`, as its docstring advises). The harness plays the engine's restart
    policy (compose's `restart: always`, a pod's): a role process that exits while the run is
    on starts again 1 s later, or once its host is back. A watcher on host A (a Zenoh client
    with the supervisor's credentials, in its own process) reports the heartbeats."""

    def __init__(self, work: Path, hosts: Hosts) -> None:
        self.work, self.hosts = work, hosts
        self.runs = work / "runs"
        self.runs.mkdir()
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(self.runs)],
            check=True,
            timeout=30,
        )
        self.folder = self.runs / RUN
        self.logs = work / "logs"
        self.logs.mkdir()
        common = ["--run", RUN, "--runs-dir", str(self.runs)]
        subprocess.run(
            [
                str(EXE),
                "prepare",
                "--preset",
                "smoke",
                *common,
                "--actors",
                "2",
                "--evaluators",
                "all",
                "--steps",
                "10000000",
                "--set",
                "learner.checkpoint_every_s=10",
                "--set",
                f"actor.spool_dir={work / 'host-b-disk'}",
            ],
            check=True,
            capture_output=True,
            timeout=120,
            env=self.env,
        )
        endpoint = f"tcp/{A_IP}:7447"
        cfg = ["--config", str(self.folder / "config.json")]
        self.argv = {
            "learner": [str(EXE), "learner", *common, *cfg, "--listen", endpoint],
            "actor0": [str(EXE), "actor", "--index", "0", *common, *cfg, "--connect", endpoint],
            "actor1": [str(EXE), "actor", "--index", "1", *common, *cfg, "--connect", endpoint],
            "evaluator": [str(EXE), "evaluate", "--follow", *common, "--connect", endpoint],
        }
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.down: set[str] = set()  # hosts being restarted
        self.restarts = 0
        self.ending = False
        self.lock = threading.Lock()
        for role in ROLES:
            self._start(role)
        self.steps: dict[int, int] = {}  # actor pid -> its last reported env steps
        self.outbox: dict[int, dict[str, int]] = {}  # actor pid -> its outbox counters
        self.watcher = subprocess.Popen(
            [
                *hosts.on(hosts.a),
                sys.executable,
                __file__,
                "--watch",
                endpoint,
                str(self.folder / "access"),
            ],
            stdout=subprocess.PIPE,
            text=True,
            env=self.env,
        )
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.keeper = threading.Thread(target=self._keep, daemon=True)
        self.keeper.start()

    @property
    def env(self) -> dict[str, str]:
        access = str(self.runs / RUN / "access")
        return {**os.environ, "MVD_ACCESS_DIR": access, "MVD_NO_ESTIMATE": "1"}

    def _start(self, role: str) -> None:
        ns = self.hosts.a if HOST_OF[role] == "A" else self.hosts.b
        with (self.logs / f"{role}.out").open("ab") as out:
            self.procs[role] = subprocess.Popen(
                [*self.hosts.on(ns), *self.argv[role]],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=self.env,
                cwd=self.work,
            )

    def _keep(self) -> None:
        """The restart policy: an exited role starts again after 1 s, unless its host is down."""
        exited: dict[str, float] = {}
        while not self.ending:
            time.sleep(0.2)
            with self.lock:
                for role, p in self.procs.items():
                    if p.poll() is None or HOST_OF[role] in self.down or self.ending:
                        continue
                    t = exited.setdefault(role, time.monotonic())
                    if time.monotonic() - t >= 1.0:
                        del exited[role]
                        self.restarts += 1
                        self._start(role)

    def _read(self) -> None:
        assert self.watcher.stdout is not None
        for line in self.watcher.stdout:
            m = json.loads(line)
            if m.get("role") == "actor":
                pid = int(m["pid"])
                self.steps[pid] = max(self.steps.get(pid, 0), int(m["counters"]["env_steps"]))
                self.outbox[pid] = m["counters"]

    def pids(self, role: str) -> list[int]:
        p = self.procs.get(role)
        return [p.pid] if p is not None and p.poll() is None else []

    def inject(self, f: Fault) -> None:
        if f.fault in SIGNALS:
            signal_role(self.pids, f)
        elif f.fault == "partition":
            self.hosts.link(up=False)
            time.sleep(f.dur_s)
            self.hosts.link(up=True)
        elif f.fault == "disk-full":
            ballast = fill_disk(self.runs)
            time.sleep(f.dur_s)
            ballast.unlink()
        else:  # host-restart: power off (every process at once), boot, start the roles
            with self.lock:
                self.down.add(f.target)
                for role in ROLES:
                    if HOST_OF[role] == f.target:
                        for pid in self.pids(role):
                            os.kill(pid, signal.SIGKILL)
            self.hosts.link(up=False)
            time.sleep(f.dur_s)
            self.hosts.link(up=True)
            with self.lock:
                self.down.discard(f.target)

    def close(self) -> int | None:
        """Stop the run as an operator does: the actors and the evaluator (SIGTERM), then, once
        the learner has taken their last chunks, the learner (its final checkpoint); the
        learner's exit status."""
        with self.lock:
            self.ending = True
        self.keeper.join(5)
        self.hosts.link(up=True)
        others = [p for role, p in self.procs.items() if role != "learner"]
        for p in others:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in others:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        time.sleep(3.0)  # the learner drains what they sent last
        learner = self.procs["learner"]
        if learner.poll() is None:
            learner.send_signal(signal.SIGTERM)
        try:
            code: int | None = learner.wait(90)
        except subprocess.TimeoutExpired:
            learner.kill()
            code = None
        self.watcher.terminate()
        try:
            self.watcher.wait(10)
        except subprocess.TimeoutExpired:
            self.watcher.kill()
        self.reader.join(10)
        return code

    def output(self) -> str:
        return "".join(f.read_text(errors="replace") for f in sorted(self.logs.glob("*.out")))


def watch(endpoint: str, access: str) -> None:
    """`--watch`: print every heartbeat of the run as a JSON line (the harness reads them)."""
    from protocol import ZenohSettings, ZenohTransport, decode, keys
    from protocol.access import Principal, client_overrides
    from protocol.messages import Heartbeat

    overrides = client_overrides(access, Principal("supervisor"))
    settings = ZenohSettings(mode="client", connect=(endpoint,), overrides=overrides)
    deadline = time.monotonic() + 120
    while True:
        try:
            session = ZenohTransport(settings)
            break
        except RuntimeError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    hb = session.subscribe(keys.heartbeat_all_key(RUN), maxsize=10_000)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    while True:
        time.sleep(0.05)
        for s in hb.drain():
            m = decode(s.payload)
            if isinstance(m, Heartbeat):
                print(
                    json.dumps({"role": m.role, "pid": m.pid, "counters": m.counters}), flush=True
                )


# -- the run -----------------------------------------------------------------------------------


def run(minutes: float, seed: int, mean_gap_s: float, work: Path, hosts: Hosts | None) -> Outcome:
    from mvd.checkpoint import CheckpointError, check_readable, list_checkpoints, load_latest

    plan = schedule(seed, minutes, mean_gap_s, 1 if hosts is None else 2)
    out = Outcome(minutes, seed, 1 if hosts is None else 2, [asdict(f) for f in plan])
    if hosts is None:
        work.joinpath("runs").mkdir()
        one = Cluster(
            work / "runs", RUN, 10_000_000, True, checkpoint_every_s=10.0, evaluators="all"
        )
        pids: Callable[[str], list[int]] = one.pids
        folder = one.folder
    else:
        two = TwoHosts(work, hosts)
        pids, folder = two.pids, two.folder
    samples: list[tuple[float, str, int]] = []
    t0 = time.monotonic()
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(5.0):
            for role in ROLES:
                for pid in pids(role):
                    samples.append((time.monotonic() - t0, role, rss_kib(pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        for f in plan:
            while time.monotonic() - t0 < f.at_s:
                time.sleep(0.2)
            if f.fault in SIGNALS and not pids(f.target):
                continue
            print(f"{time.monotonic() - t0:7.1f} s: {f.fault} {f.target} ({f.dur_s} s)", flush=True)
            out.injected += 1
            out.kinds[f.fault] = out.kinds.get(f.fault, 0) + 1
            if hosts is None:
                signal_role(pids, f)
            else:
                two.inject(f)
        while time.monotonic() - t0 < minutes * 60:
            time.sleep(0.5)
    finally:
        stop.set()
        sampler.join(10)
        if hosts is None:
            one.close()  # Ctrl-C of `up`: the run stops with a final checkpoint
            out.exit = one.proc.returncode
        else:
            out.exit = two.close()
    time.sleep(1.0)
    if hosts is None:
        log = "".join(one.output)
        out.restarts = log.count("restarting ")
        steps, outbox = one.steps, {}
        if one.progress is not None:
            out.ingested = one.progress.env_steps
    else:
        log = two.output()
        out.restarts = two.restarts
        steps, outbox = two.steps, two.outbox
    out.said = {
        "partitioned": log.count("partitioned: the learner is unreachable"),
        "back": log.count("s partitioned: "),
        "disk full": log.count("cannot write "),
    }
    out.produced = sum(steps.values())
    found = load_latest(folder / "checkpoints")
    if found is not None:  # the final one: what a resume starts from
        counters = found[1]["counters"]
        out.ingested = max(out.ingested, int(counters["env_steps"]))
        out.seq_gaps = int(counters["seq_gaps"])
        for k, v in counters.items():
            if ("drop" in k or k == "seq_gaps") and isinstance(v, int) and v:
                out.drops[f"learner {k}"] = v
        for k, v in (counters.get("drops") or {}).items():
            if v:
                out.drops[f"learner {k}"] = int(v)
    for c in outbox.values():
        for k in ("chunks_held_dropped", "chunks_unconfirmed_dropped"):
            if c.get(k):
                out.drops[f"actors {k}"] = out.drops.get(f"actors {k}", 0) + int(c[k])
    out.lost = max(0, out.produced - out.ingested)
    out.actor_processes = len(steps)
    out.lost_bound = out.actor_processes * (CHUNK_STEPS - 1)
    ckpts = list_checkpoints(folder / "checkpoints")
    out.checkpoints = len(ckpts)
    out.unreadable = len(list((folder / "checkpoints").glob("*.corrupt")))
    for path in ckpts:
        try:
            check_readable(path)
        except CheckpointError:
            out.unreadable += 1
    end = max((t for t, _, _ in samples), default=0.0)
    for role in ROLES:
        mid = [k for t, r, k in samples if r == role and end / 4 <= t < end / 2]
        late = [k for t, r, k in samples if r == role and t >= 3 * end / 4]
        if mid and late and max(mid) > 0:
            out.rss_ratio[role] = round(max(late) / max(mid), 3)
    with (folder / "eval.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["camera_set"] == "all"]
    evals = sorted({int(r["env_step"]) for r in rows})
    out.max_eval_gap = max((b - a for a, b in itertools.pairwise(evals)), default=0)
    return out


def signal_role(pids: Callable[[str], list[int]], f: Fault) -> None:
    """A signal fault on the role's (first) process; a SIGSTOP is followed by SIGCONT after
    `f.dur_s`. Whatever dies is restarted by `up`'s supervisor or the two-host harness."""
    for pid in pids(f.target)[:1]:
        os.kill(pid, getattr(signal, f.fault))
    if f.fault == "SIGSTOP":
        time.sleep(f.dur_s)
        for p in pids(f.target):
            os.kill(p, signal.SIGCONT)


def _interrupt(_signum: int, _frame: object) -> None:
    """SIGTERM (a timeout, kill) stops the harness as Ctrl-C does: the run is stopped, the
    namespaces deleted and the tmpfs unmounted."""
    raise KeyboardInterrupt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mean-gap-s", type=float, default=45.0)
    ap.add_argument("--hosts", type=int, choices=(1, 2), default=2)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--logs", type=Path, help="copy the role logs here at the end (two hosts)")
    ap.add_argument("--watch", nargs=2, metavar=("ENDPOINT", "ACCESS_DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.watch:
        watch(*args.watch)
        return
    signal.signal(signal.SIGTERM, _interrupt)
    with tempfile.TemporaryDirectory() as tmp:
        if args.hosts == 1:
            o = run(args.minutes, args.seed, args.mean_gap_s, Path(tmp), None)
        else:
            hosts = Hosts()
            hosts.create()
            try:
                o = run(args.minutes, args.seed, args.mean_gap_s, Path(tmp), hosts)
            finally:
                hosts.destroy()
                if (Path(tmp) / "runs").is_mount():
                    subprocess.run(["umount", "-l", str(Path(tmp) / "runs")], check=False)
                if args.logs is not None:
                    shutil.copytree(Path(tmp) / "logs", args.logs, dirs_exist_ok=True)
    result = asdict(o)
    if args.write:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(o.kinds.items()))
        drops = ", ".join(f"{k} {v}" for k, v in o.drops.items()) or "none"
        text = (
            f"{SECTION}\n\n"
            f"`.venv/bin/python benchmarks/chaos.py --hosts {o.hosts} --minutes {args.minutes:g} "
            f"--seed {args.seed} --write` on {time.strftime('%Y-%m-%d')}, {machine()}.\n\n"
            f"| faults injected | restarts | produced | ingested | lost | drops (reason) | "
            f"checkpoints (unreadable) | RSS late/mid by role | largest evaluation gap |\n"
            f"|---|---|---|---|---|---|---|---|---|\n"
            f"| {o.injected}: {kinds} | {o.restarts} | {o.produced:,} | {o.ingested:,} | "
            f"{o.lost:,} | {drops} | {o.checkpoints} ({o.unreadable}) | "
            f"{', '.join(f'{k} {v:.2f}' for k, v in o.rss_ratio.items())} | "
            f"{o.max_eval_gap} env steps (every {EVAL_EVERY}) |\n"
        )
        write_section(ROOT / "BENCHMARKS.md", SECTION, text)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
