"""Fault suite (issue 17): each fault on a smoke run, and what came of it. Minutes, not part of
`make test` (the fast cases are tests: tests/test_faults.py, test_trust_*.py, test_access.py).

Run: .venv/bin/python benchmarks/faults.py [--steps 800] [--only learner-sigkill,...] [--write]

Every case runs `mvd-cluster up --preset smoke --actors 2 --evaluators none` on its own free
port in a temporary runs folder, with checkpoints every 2 s, and (from this process, a Zenoh
client of the run) counts the env steps the actors report in their heartbeats (per process,
the last count each sent: a process's own steps; a final heartbeat on exit). Columns:
- produced: env steps the actor processes took; ingested: the learner's final env-step
  count (steps in its replay, carried across restarts by the checkpoint); lost = the
  difference (steps of chunks that died with a learner, or were taken after the budget).
- seq gaps: chunks the learner counted as missing; restarts: the supervisor's restart lines;
  recovery: seconds from the fault until the learner's updates rose again.
`--write` replaces the "## Fault suite (benchmarks/faults.py)" section of BENCHMARKS.md.
Processes are found by their run folder in the command line (pgrep -f), never by name.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine, write_section  # noqa: E402
from protocol import ZenohSettings, ZenohTransport, decode, encode, keys  # noqa: E402
from protocol.messages import Heartbeat, Progress  # noqa: E402

SECTION = "## Fault suite (benchmarks/faults.py)"
EXE = Path(sys.executable).with_name("mvd-cluster")
RUN_TIMEOUT_S = 240.0


@dataclass
class Case:
    name: str
    fault: str
    """What is done to the run (for the table)."""
    inject: Callable[[Cluster], float | None] | None = None
    """Does the fault; returns its time (monotonic) for the recovery column, or None."""
    access: bool = True
    """Access control on (up's default); off only where a rogue client must get in."""
    disk_mb: int = 0
    """> 0: the run folder lives on a tmpfs of this size (the disk-full case; needs root)."""
    steps: int | None = None
    """The budget when the case needs a longer run than --steps (None: --steps)."""
    checkpoint_every_s: float = 2.0


@dataclass
class Result:
    case: str
    fault: str
    outcome: str
    produced: int = 0
    ingested: int = 0
    seq_gaps: int = 0
    restarts: int = 0
    recovery_s: float | None = None
    notes: list[str] = field(default_factory=list)


class Cluster:
    """One `mvd-cluster up` of the smoke preset and a client session watching it."""

    def __init__(
        self,
        runs: Path,
        run: str,
        steps: int,
        access: bool,
        checkpoint_every_s: float = 2.0,
        evaluators: str = "none",
    ) -> None:
        self.runs, self.run = runs, run
        self.folder = runs / run
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        # access control (up's default) writes the run's credentials into its folder; the
        # watcher joins with them, as `status` does
        self.access = self.folder / "access" if access else None
        self.proc = subprocess.Popen(
            [
                str(EXE),
                "up",
                "--preset",
                "smoke",
                "--run",
                run,
                "--runs-dir",
                str(runs),
                "--listen",
                self.endpoint,
                "--no-live",
                "--actors",
                "2",
                "--evaluators",
                evaluators,
                "--steps",
                str(steps),
                "--set",
                f"learner.checkpoint_every_s={checkpoint_every_s}",
                "--set",
                f"network.access_control={str(access).lower()}",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.output: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.steps: dict[int, int] = {}  # actor pid -> its last reported env steps
        self.resent: dict[int, int] = {}  # actor pid -> chunks it resent to a learner back
        self.beats: dict[int, int] = {}  # actor pid -> heartbeats seen
        self.progress: Progress | None = None
        self.watcher: ZenohTransport | None = None
        self._stop = threading.Event()
        self.poller = threading.Thread(target=self._watch, daemon=True)
        self.poller.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)

    def _watch(self) -> None:
        overrides: tuple[tuple[str, str], ...] = ()
        if self.access is not None:
            from protocol.access import MANIFEST_FILE, Principal, client_overrides

            deadline = time.monotonic() + 60
            while not (self.access / MANIFEST_FILE).exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            overrides = client_overrides(self.access, Principal("supervisor"))
        settings = ZenohSettings(mode="client", connect=(self.endpoint,), overrides=overrides)
        deadline = time.monotonic() + 60
        while self.watcher is None and not self._stop.is_set():
            try:
                self.watcher = ZenohTransport(settings)
            except RuntimeError:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.5)
        if self.watcher is None:
            return
        hb = self.watcher.subscribe(keys.heartbeat_all_key(self.run), maxsize=10_000)
        prog = self.watcher.subscribe(keys.progress_key(self.run), maxsize=100)
        while not self._stop.wait(0.01):
            for s in hb.drain():
                m = decode(s.payload)
                if isinstance(m, Heartbeat) and m.role == "actor":
                    self.steps[m.pid] = max(self.steps.get(m.pid, 0), m.counters["env_steps"])
                    self.beats[m.pid] = self.beats.get(m.pid, 0) + 1
                    self.resent[m.pid] = m.counters.get("chunks_resent", 0)
            for s in prog.drain():
                m = decode(s.payload)
                if isinstance(m, Progress):
                    self.progress = m

    def updates(self) -> int:
        path = self.folder / "progress.csv"
        if not path.exists():
            return 0
        with path.open() as f:
            rows = list(csv.DictReader(f))
        return int(rows[-1]["updates"]) if rows else 0

    def pids(self, what: str) -> list[int]:
        config = f"{self.folder}/config.json"
        pattern = {
            "learner": f"roles learner --config {config}",
            "actor0": f"roles actor --config {config} --index 0",
            "actor1": f"roles actor --config {config} --index 1",
            "evaluator": f"roles evaluator --config {config}",
        }[what]
        out = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True)
        return [int(p) for p in out.stdout.split()]

    def wait(self, cond: Callable[[], object], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            if self.proc.poll() is not None:
                return bool(cond())
            time.sleep(0.2)
        return False

    def finish(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def close(self) -> None:
        if self.proc.poll() is None:  # ours: Ctrl-C first (a final checkpoint), then kill
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._stop.set()
        self.poller.join(10)
        self.reader.join(10)
        if self.watcher is not None:
            self.watcher.close()


# -- the faults ----------------------------------------------------------------------------------


def _kill(c: Cluster, what: str, sig: int, after_s: float = 0.0) -> float | None:
    """Signal `what` once the run updates (the learner: once it has a checkpoint, then
    `after_s` later); None if it is gone first."""
    if not c.wait(lambda: c.updates() > 30 and c.pids(what), 120):
        return None
    if what == "learner" and not c.wait(lambda: any(c.folder.glob("checkpoints/*.pt")), 60):
        return None
    time.sleep(after_s)
    alive = c.pids(what)
    if not alive:  # the run ended first
        return None
    pid = alive[0]
    if what == "actor0":
        # right after one of its heartbeats (one a second): the steps it took since, which no
        # heartbeat reports (the produced column), are a few, not up to a second's
        seen, deadline = c.beats.get(pid, 0), time.monotonic() + 5
        while c.beats.get(pid, 0) == seen and time.monotonic() < deadline:
            time.sleep(0.002)
    os.kill(pid, sig)
    return time.monotonic()


def sigkill_actor(c: Cluster) -> float | None:
    return _kill(c, "actor0", signal.SIGKILL)


def sigkill_learner(c: Cluster) -> float | None:
    return _kill(c, "learner", signal.SIGKILL)


def sigkill_learner_late(c: Cluster) -> float | None:
    """The learner killed 5 s after its first checkpoint (checkpoints every 10 s): 5 s of
    chunks that only the actors still hold."""
    return _kill(c, "learner", signal.SIGKILL, after_s=5.0)


def sigstop_learner(c: Cluster) -> float | None:
    t = _kill(c, "learner", signal.SIGSTOP)
    if t is not None:
        time.sleep(12.0)  # past Zenoh's 10 s lease: every client sees the router go
        for pid in c.pids("learner"):
            os.kill(pid, signal.SIGCONT)
    return t


def _rogue(c: Cluster, overrides: tuple[tuple[str, str], ...] = ()) -> ZenohTransport | None:
    try:
        return ZenohTransport(
            ZenohSettings(mode="client", connect=(c.endpoint,), overrides=overrides)
        )
    except RuntimeError:
        return None


def fake_done_and_weights(c: Cluster) -> float | None:
    """A client of the run (no access control) puts a `done` progress and foreign weights."""
    if not c.wait(lambda: c.progress is not None and c.updates() > 30, 120):
        return None
    rogue = _rogue(c)
    if rogue is None:
        return None
    p = c.progress
    assert p is not None
    t = time.monotonic()
    for k in range(20):
        rogue.publish(keys.progress_key(c.run), encode(replace(p, done=True, seq=p.seq + k)))
        rogue.publish(
            keys.progress_key(c.run), encode(replace(p, sender="evil", done=True, seq=k + 1))
        )
        time.sleep(0.05)
    rogue.close()
    return t


def rogue_with_access(c: Cluster) -> float | None:
    """Access control on: a client without credentials tries to join; an actor's credentials
    try to publish a `done` progress."""
    if not c.wait(lambda: c.progress is not None and c.updates() > 30, 120):
        return None
    from protocol.access import Principal, client_overrides

    t = time.monotonic()
    anon = _rogue(c)
    c_notes.append("unauthenticated client " + ("JOINED" if anon else "refused"))
    if anon is not None:
        anon.close()
    assert c.access is not None and c.progress is not None
    actor = _rogue(c, client_overrides(c.access, Principal("actor", "actor1")))
    if actor is not None:
        done = replace(c.progress, done=True, env_steps=10**9)  # passes protocol.trust
        for _ in range(20):
            actor.publish(keys.progress_key(c.run), encode(done))
            time.sleep(0.05)
        actor.close()
    return t


def fill_disk(folder: Path) -> Path:
    """Fill the filesystem of `folder` to its last byte with a ballast file (returned: unlink
    it to free the disk)."""
    ballast = folder / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * (1 << 16))
    except OSError:
        pass
    finally:
        os.close(fd)
    return ballast


def disk_full(c: Cluster) -> float | None:
    """Fill the run's disk (its own tmpfs) to the last byte for 20 s (ten checkpoint
    intervals, many progress rows), then free it."""
    if not c.wait(lambda: c.updates() > 30 and any(c.folder.glob("checkpoints/*.pt")), 120):
        return None
    ballast = fill_disk(c.runs)
    t = time.monotonic()
    time.sleep(20.0)
    ballast.unlink()
    said = any("cannot write its files" in line for line in c.output)
    c_notes.append("console said 'cannot write its files'" if said else "console said NOTHING")
    return t


def csv_intact(path: Path) -> str:
    """Whether every row of a CSV has all its columns and env_steps never goes back."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    broken = [r for r in rows if None in r.values() or None in r]
    steps = [int(r["env_steps"]) for r in rows if r.get("env_steps")]
    ordered = all(a <= b for a, b in itertools.pairwise(steps))
    ok = not broken and ordered
    return f"{path.name}: {len(rows)} rows, " + ("intact" if ok else f"{len(broken)} BROKEN")


c_notes: list[str] = []

CASES = [
    Case("none", "no fault (baseline)"),
    Case("actor-sigkill", "SIGKILL actor0 mid-run", sigkill_actor),
    Case("learner-sigkill", "SIGKILL the learner after a checkpoint", sigkill_learner),
    Case(
        "learner-sigkill-late",
        "SIGKILL the learner 5 s after a checkpoint (every 10 s), 4,000 steps",
        sigkill_learner_late,
        steps=4000,
        checkpoint_every_s=10.0,
    ),
    Case("learner-sigstop", "SIGSTOP the learner 12 s, then SIGCONT", sigstop_learner),
    Case(
        "fake-done",
        "a client puts done=True progress (access control off)",
        fake_done_and_weights,
        access=False,
    ),
    Case(
        "access-control",
        "access on (the default): anonymous join; actor creds put done progress",
        rogue_with_access,
    ),
    Case(
        "disk-full",
        "the run's disk full for 20 s (a 64 MB tmpfs filled), 2,000 steps",
        disk_full,
        disk_mb=64,
        steps=2000,
    ),
]


def run_case(case: Case, steps: int, runs: Path) -> Result:
    res = Result(case.name, case.fault, "?")
    c_notes.clear()
    if case.disk_mb:
        runs = runs / f"{case.name}-disk"
        runs.mkdir()
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={case.disk_mb}m", "tmpfs", str(runs)],
            check=True,
            timeout=30,
        )
    c = Cluster(runs, case.name, case.steps or steps, case.access, case.checkpoint_every_s)
    try:
        t_fault = case.inject(c) if case.inject else None
        if case.inject and t_fault is None:
            res.notes.append("fault not injected")
        if t_fault is not None:
            before = c.updates()
            if c.wait(lambda: c.updates() > before + 5, 120):
                res.recovery_s = time.monotonic() - t_fault
        rc = c.finish(RUN_TIMEOUT_S)
        time.sleep(1.5)  # the last heartbeats
        res.outcome = (
            "finished (exit 0)"
            if rc == 0
            else f"exit {rc}"
            if rc is not None
            else (f"did not finish in {RUN_TIMEOUT_S:.0f} s")
        )
    finally:
        c.close()
    out = "".join(c.output)
    res.restarts = len(re.findall(r"restarting \S+ \(restart", out))
    res.produced = sum(c.steps.values())
    if resent := sum(c.resent.values()):
        res.notes.append(f"actors resent {resent} chunk(s)")
    p = c.progress
    if p is not None:
        res.ingested = p.env_steps
        res.seq_gaps = int(p.drops.get("seq_gaps", 0))
        if not p.done:
            res.notes.append("no done progress seen")
    res.notes += c_notes
    if case.disk_mb:
        res.notes.append(csv_intact(c.folder / "progress.csv"))
        pts = list((c.folder / "checkpoints").glob("*.pt"))
        bad = list((c.folder / "checkpoints").glob("*.corrupt"))
        res.notes.append(f"checkpoints after: {len(pts)}, corrupt {len(bad)}")
        subprocess.run(["umount", "-l", str(runs)], check=False, timeout=30)
    return res


def table(results: list[Result]) -> list[str]:
    lines = [
        "| fault | outcome | produced | ingested | lost | seq gaps | restarts | recovery (s) "
        "| notes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        rec = f"{r.recovery_s:.1f}" if r.recovery_s is not None else "-"
        lines.append(
            f"| {r.fault} | {r.outcome} | {r.produced:,} | {r.ingested:,} | "
            f"{r.produced - r.ingested:,} | {r.seq_gaps} | {r.restarts} | {rec} | "
            f"{'; '.join(r.notes) or '-'} |"
        )
    return lines


READING = (
    "Reading it: lost includes the actors' partial chunks when the budget ends (never sent, up "
    "to a chunk per actor: the baseline's); a SIGKILLed actor is killed right after one of "
    "its heartbeats, so the steps of its unfinished chunk (lost with it) are not in produced "
    "either. A SIGKILLed learner loses nothing: the actors keep every chunk until the "
    "learner's progress says a checkpoint holds it, and resend what the resumed learner lacks "
    "(its progress says what it has); the notes count the chunks resent, and seq gaps stay 0. "
    "Before the resend (commit 96f17dc, the same 'SIGKILL 5 s after a checkpoint' case, run in "
    "the same session, 2026-12-17): 4,454 produced, 4,000 ingested, 454 lost, 44 seq gaps (the "
    "chunks ingested after the last checkpoint). A frozen learner (SIGSTOP past Zenoh's 10 s "
    "lease) loses nothing either: the actors watch its liveliness token, stop stepping, hold "
    "their chunks, and resend any that were in flight when it went. Fake `done` progress, "
    "from a "
    "client with access control off or with an actor's credentials, does not stop the run "
    "(protocol/trust.py; with access control on, the router refuses it first); an "
    "unauthenticated client cannot join (access control is `up`'s default). On a full disk the "
    "run goes on: CSV rows are held and written once there is room (no row lost, none half "
    "written), a failed checkpoint is retried, the supervisor's console says so; its recovery "
    "is the time the disk was full (the column reads progress.csv, whose rows are held "
    "meanwhile)."
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--only", default="", help="comma-separated case names")
    ap.add_argument("--write", action="store_true", help="write the BENCHMARKS.md section")
    args = ap.parse_args()
    only = {s for s in args.only.split(",") if s}
    runs = Path(tempfile.mkdtemp(prefix="mvd-faults-"))
    results = []
    t0 = time.monotonic()
    try:
        for case in CASES:
            if only and case.name not in only:
                continue
            r = run_case(case, args.steps, runs)
            results.append(r)
            print("\n".join(table([r])[2:]), flush=True)
    finally:
        shutil.rmtree(runs, ignore_errors=True)
    lines = [
        SECTION,
        "",
        f"`.venv/bin/python benchmarks/faults.py --write` ({time.monotonic() - t0:.0f} s): "
        f"each fault on `mvd-cluster up --preset smoke --actors 2 --evaluators none --steps "
        f"{args.steps}` (checkpoints every 2 s). produced = env steps the actor processes "
        "report (heartbeats, per process); ingested = the learner's final env-step count; "
        "lost = the difference; recovery = fault to updates rising again.",
        "",
        *table(results),
        "",
        READING,
        "",
        f"Machine: {machine()}.",
    ]
    if args.write:
        write_section(ROOT / "BENCHMARKS.md", SECTION, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
