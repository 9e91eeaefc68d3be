"""`mvd-cluster up`: spawn the learner, N actors and the evaluators, watch them, show a live table.

The design in full: docs/design/deploy.supervisor.md.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console, Group
from rich.live import Live

from deploy import console as console_view
from deploy.console import LiveState, eval_series
from deploy.runs import one_line, write_access, write_endpoints
from mvd.config import RunConfig, camera_set_name, eval_camera_sets, save_config, train_cameras
from mvd.runlog import run_dir
from protocol import keys
from protocol.codec import Limits
from protocol.messages import EvalResult, Heartbeat, Progress
from protocol.receive import ReceiveCounters, receive
from protocol.session import ACCESS_ENV, SessionStoppedError, open_transport
from protocol.transport import Subscription, Transport
from protocol.trust import learner_message_ok
from runtime.process import EXIT_NO_READABLE_CHECKPOINT, PARENT_ENV

STOP_TIMEOUT_S = 10.0
LEARNER_STOP_TIMEOUT_S = 180.0
"""The learner's final checkpoint carries the replay (tens of seconds for a large one)."""
FINAL_EVAL_TIMEOUT_S = 300.0
"""How long the evaluators may go on once the learner has finished (it waits for them itself
first: learner.worker.DONE_WAIT_S)."""
LEARNER_START_TIMEOUT_S = 120.0
MAX_BACKOFF_S = 30.0
BACKOFF_RESET_UPTIME_S = 60.0
"""A child that ran this long before it died restarts after 1 s again (the backoff is for crash
loops: without the reset, a role killed now and then waited 30 s from its fifth restart on, and
an evaluator missed four evaluations each time: benchmarks/chaos.py)."""
CRASH_LOOP_CRASHES = 5
CRASH_LOOP_UPTIME_S = 300.0
"""A child that crashed CRASH_LOOP_CRASHES times in a row, each within CRASH_LOOP_UPTIME_S of
its start, fails the same way every time (a config its hardware cannot run, a broken install):
it is not restarted again. Without the learner, or without any actor, the run stops (status
1); without an evaluator it goes on. A restart after a transient fault (a kill, an OOM) lives
longer than that, and its count starts again."""
STALE_AFTER_S = 15.0
BUSY_NOTE_S = 60
"""A process whose loop has not come round for this long (its heartbeat's `loop_s`) is said
to be busy, once per spell."""

CHILD_ENV = {
    # glibc maps/unmaps each >32 MB activation on every op without these (replay sampling is
    # 2-4x slower with glibc's defaults: BENCHMARKS.md, replay).
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": "100000000000",
    "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    # OpenMP threads sleep instead of spinning when they wait: with actors and evaluators on the
    # same cores a spinning learner update took 5.2 s instead of 2.2 s (issue 19; idle: +7 %).
    "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
    "PYTHONUNBUFFERED": "1",
}


ROLE_NICE = {"learner": 0, "actor": 9, "evaluator": 9}
"""How much nicer than the supervisor each role's session runs (clamped at 19): the learner
first. On a machine the roles share, the learner's OpenMP threads meet at a barrier in every
op, so an actor or evaluator that takes one of its cores stalls both threads. Measured on the
32 px study's MVD run (2 threads, 2 cores; BENCHMARKS.md, "The study's MVD run in place"): with
actors and evaluators 9 nicer (weights ~7:1) the learner went at 0.69 env steps/s during
evaluation rounds against 0.41 at equal weights, the rounds taking 1.5x as long, and at the same
pace between them: ~4 % of the run's wall time. Nothing starves: a learner that waits for data
(the rate limiter) leaves its cores to the actors. Where each role has cores of its own the
values change nothing."""


def role_nice(role: str, own: int | None = None) -> int:
    """The nice value of a `role`'s session under a supervisor of nice `own` (default: this
    process's): `own` + ROLE_NICE[role], at most 19."""
    base = os.getpriority(os.PRIO_PROCESS, 0) if own is None else own
    return min(19, base + ROLE_NICE[role])


def nice_session(pid: int, nice: int | None = None) -> None:
    """Give the scheduler autogroup of `pid` (a process that leads a new session) the nice value
    `nice` (default: this process's). With Linux's autogroup scheduling (on by default) every
    session is one group that gets an equal share of the CPU whatever its processes' nice
    values: a study's `nice -n 10` runs got as much CPU as interactive work until their
    sessions were niced too. Best effort: nothing happens where /proc/PID/autogroup is absent."""
    value = os.getpriority(os.PRIO_PROCESS, 0) if nice is None else nice
    with contextlib.suppress(OSError):
        Path(f"/proc/{pid}/autogroup").write_text(f"{value}\n")


@dataclass
class Child:
    name: str
    role: str
    argv: list[str]
    log_path: Path
    threads: int
    env: dict[str, str] = field(default_factory=dict)
    """Extra environment of the process (the run's access folder)."""
    nice: int | None = None
    """Its session's nice value (`role_nice`); None: the supervisor's own."""
    popen: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    backoff_s: float = 1.0
    restart_at: float | None = None
    finished: bool = False
    """Exited with status 0 on its own (its work is done): not restarted."""
    exit_codes: list[int] = field(default_factory=list)
    started_at: float = 0.0
    quick_crashes: int = 0
    """Crashes in a row, each within CRASH_LOOP_UPTIME_S of the start (a crash loop: 5)."""
    given_up: bool = False
    """In a crash loop: not restarted again."""
    stale: bool = False
    """Alive but no heartbeat for STALE_AFTER_S."""

    def start(self) -> None:
        env = {
            **os.environ,
            **CHILD_ENV,
            **self.env,
            "OMP_NUM_THREADS": str(self.threads),
            PARENT_ENV: str(os.getpid()),  # the child dies with this supervisor (SIGKILL too)
        }
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
        argv = self.argv + (["--incarnation", str(self.restarts)] if self.role == "actor" else [])
        self.popen = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        nice_session(self.popen.pid, self.nice)
        log.close()
        self.started_at = time.monotonic()
        self.restart_at = None

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            assert self.popen is not None
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, sig)


class Supervisor:
    def __init__(
        self, cfg: RunConfig, *, console: Console | None = None, fresh: bool = False
    ) -> None:
        self.cfg = cfg
        self.path = run_dir(cfg.runs_dir, cfg.run_id)
        self.config_path = self.path / "config.json"
        save_config(cfg, self.config_path)
        write_endpoints(self.path, cfg)
        # Access control: the run's credentials; every child authenticates with them (through
        # MVD_ACCESS_DIR) and the learner's router admits nobody else.
        self.access = write_access(self.path, cfg) if cfg.network.access_control else None
        if console is None:  # logs (no terminal): wide enough for the final table
            console = Console() if Console().is_terminal else Console(width=150)
        self.console = console
        self.state = LiveState()
        self.stopping = threading.Event()
        self.failure: str | None = None
        """Why the run stopped on its own before its budget (a crash loop), or None."""
        self.refused = ReceiveCounters()
        """Progress messages dropped by the trust check (not from the learner, a fake done)."""
        self._restarted_at: float | None = None
        """When the learner was last restarted, until its first progress says where it is."""
        self._progress_at = 0.0
        self._write_errors: dict[str, tuple[dict[str, int], float]] = {}
        """process id -> (its write-error counters when last said, when)."""
        self._busy: set[str] = set()
        """Processes said to be busy (`_note_busy`) and not yet back in their loop."""
        py = sys.executable
        cfg_arg = ["--config", str(self.config_path)]
        logs = self.path / "logs"
        learner_threads = max(1, cfg.agent.threads or os.cpu_count() or 1)
        role = [py, "-m", "deploy.roles"]
        self.learner = Child(
            "learner",
            "learner",
            [*role, "learner", *cfg_arg, *(["--fresh"] if fresh else [])],
            logs / "learner.log",
            threads=learner_threads,
        )
        self.actors = [
            Child(
                f"actor{k}",
                "actor",
                [*role, "actor", *cfg_arg, "--index", str(k)],
                logs / f"actor{k}.log",
                threads=cfg.actor.threads,
            )
            for k in range(cfg.actor.num_actors)
        ]
        all_cams = train_cameras(cfg)
        self.evaluators = [
            Child(
                f"eval-{camera_set_name(cams, all_cams)}",
                "evaluator",
                [*role, "evaluator", *cfg_arg, "--cameras", ",".join(cams)],
                logs / f"eval-{camera_set_name(cams, all_cams)}.log",
                threads=1,
            )
            for cams in eval_camera_sets(cfg)
        ]

        own = os.getpriority(os.PRIO_PROCESS, 0)
        for child in self.children:
            child.nice = role_nice(child.role, own)
        if self.access is not None:
            for child in self.children:
                child.env[ACCESS_ENV] = str(self.access)

    @property
    def children(self) -> list[Child]:
        return [self.learner, *self.actors, *self.evaluators]

    # -- lifecycle ---------------------------------------------------------------------------
    def run(self, *, live: bool = True, log_every_s: float = 10.0) -> int:
        """Run the cluster to the end of its budget (or Ctrl-C); returns an exit status.

        With `live` and a terminal: the live table; otherwise (piped output, `--no-live`) one
        progress line every `log_every_s`. At the end, and after Ctrl-C, the final table (after
        every child stopped) and a summary: run folder, steps, best and last success per camera
        set, the command that resumes the run."""
        previous = signal.signal(signal.SIGINT, lambda *_: self.stopping.set())
        signal.signal(signal.SIGTERM, lambda *_: self.stopping.set())
        transport = None
        code = 1
        started = False
        try:
            # Every child at once: actors and evaluators import torch and build their envs
            # while the learner starts, then wait for its router (open_transport retries; a
            # stop while they wait ends them at once).
            for c in self.children:
                c.start()
            gone = self._stopping_or_learner_gone()
            try:
                transport = open_transport(
                    self.cfg.network,
                    "supervisor",
                    wait_s=LEARNER_START_TIMEOUT_S,
                    access=self.access,
                    stop=gone,
                )
            except SessionStoppedError:  # Ctrl-C, or the learner died before its router was up
                return 130 if self.stopping.is_set() else self._learner_exited_at_start()
            except RuntimeError as e:  # the learner is alive but its router never answered
                why = _last_error(self.learner.log_path)
                eps = ", ".join(self.cfg.network.connect or self.cfg.network.listen)
                self.console.print(
                    f"error: cannot reach the learner at {eps} ({one_line(e).split(': ')[-1]})"
                    f"{f'; its log says: {why}' if why else ''}; see {self.learner.log_path}",
                    style="red",
                    markup=False,
                    highlight=False,
                    soft_wrap=True,
                )
                return 1
            finally:
                gone.set()
            self._watch(transport)
            started = True
            code = self._loop(live and self.console.is_terminal, log_every_s)
            return code
        finally:
            self.stop()
            if transport is not None:
                transport.close()
            signal.signal(signal.SIGINT, previous)
            if started:
                self.console.print(self.table())
                self.console.print(self.summary(), highlight=False, soft_wrap=True)

    def _watch(self, transport: Transport) -> None:
        run = self.cfg.run_id
        limits = Limits(cameras=frozenset(train_cameras(self.cfg)))
        counters = ReceiveCounters()
        # each key with the one kind it carries (another is a "wrong_type" drop)
        self._subs: list[tuple[Subscription, type[Progress | EvalResult | Heartbeat]]] = [
            (transport.subscribe(keys.progress_key(run), maxsize=8, newest_wins=True), Progress),
            (transport.subscribe(keys.eval_all_key(run), maxsize=64), EvalResult),
            (transport.subscribe(keys.heartbeat_all_key(run), maxsize=256), Heartbeat),
        ]

        def on_alive(key: str, alive: bool) -> None:
            pid = keys.parse_alive_key(key)[2]
            with self.state.lock:
                (self.state.alive.add if alive else self.state.alive.discard)(pid)

        self._live_handle = transport.watch_liveliness(keys.alive_all_key(run), on_alive)
        self._receive = (limits, run, counters)

    def _drain(self) -> None:
        for sub, kind in self._subs:
            for m in receive(sub, *self._receive, expect=kind):
                self.record(m)

    def record(self, msg: object) -> None:
        """Take one received message into the live state (progress, evaluations, heartbeats).
        Progress counts only from the learner (`protocol.trust.learner_message_ok`: a fake
        `done` or another sender is counted in `self.refused` and dropped)."""
        if isinstance(msg, Progress) and not learner_message_ok(
            msg, self.refused, total_steps=self.cfg.total_steps
        ):
            return
        with self.state.lock:
            if isinstance(msg, Progress):
                self.state.progress = msg
                self._progress_at = time.monotonic()
                self.state.rate.add(time.monotonic(), msg.env_steps)
            elif isinstance(msg, EvalResult):
                key = eval_series(msg)
                self.state.evals[key] = msg
                best = self.state.best.get(key)
                if best is None or msg.success_rate > best.success_rate:
                    self.state.best[key] = msg
            elif isinstance(msg, Heartbeat):
                self.state.heartbeats[msg.process_id] = time.monotonic()
                self._note_write_errors(msg)
                self._note_busy(msg)

    def _note_busy(self, hb: Heartbeat) -> None:
        """Say once per spell when a process heartbeats from its thread (`loop_s`: the learner)
        but its loop has not come round for BUSY_NOTE_S: alive and busy (a long update, a
        checkpoint), not unreachable; a hang shows here too, as a spell that never ends."""
        loop_s = hb.counters.get("loop_s", 0)
        if loop_s < BUSY_NOTE_S:
            self._busy.discard(hb.process_id)
        elif hb.process_id not in self._busy:
            self._busy.add(hb.process_id)
            self.console.log(
                f"{hb.process_id} busy: one iteration of its loop has run {loop_s} s (a long "
                "update or checkpoint); it is alive and heartbeating"
            )

    def _note_write_errors(self, hb: Heartbeat) -> None:
        """Say on the console when a process cannot write its files (disk full: its own log may
        be on the same disk), again whenever the count grows but at most every 30 s."""
        errors = {k: v for k, v in hb.counters.items() if k.endswith("write_errors") and v}
        seen, said_at = self._write_errors.get(hb.process_id, ({}, -float("inf")))
        grew = any(v > seen.get(k, 0) for k, v in errors.items())
        if grew and time.monotonic() - said_at >= 30.0:
            what = ", ".join(f"{k} {v}" for k, v in sorted(errors.items()))
            self.console.print(
                f"{hb.process_id} cannot write its files ({what}; disk full?): it goes on and "
                f"retries, holding what it could not write; check the disk of {self.path}",
                style="red",
                markup=False,
                highlight=False,
                soft_wrap=True,
            )
            self._write_errors[hb.process_id] = (errors, time.monotonic())

    def _stopping_or_learner_gone(self) -> threading.Event:
        """An event set on Ctrl-C or once the learner process has exited (a busy port, a bad
        config: its router will never come), polled by a thread until then or until set."""
        event = threading.Event()

        def watch() -> None:
            while not event.is_set() and not self.stopping.wait(0.1) and self.learner.alive:
                pass
            event.set()

        threading.Thread(target=watch, name="learner-start", daemon=True).start()
        return event

    def _learner_exited_at_start(self) -> int:
        """The learner is gone before the run started: one line with its reason; 2 if it
        refused to start the run over (`_no_readable_checkpoint`), else 1."""
        if self._no_readable_checkpoint():
            return 2
        why = _last_error(self.learner.log_path)
        self.console.print(
            f"learner exited at start{f' ({why})' if why else ''}; see {self.learner.log_path}",
            style="red",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        return 1

    def _no_readable_checkpoint(self) -> bool:
        """The learner refused to start the run over (its checkpoints exist, none reads): one
        line that says how to go on; True if so."""
        popen = self.learner.popen
        if popen is None or popen.poll() != EXIT_NO_READABLE_CHECKPOINT:
            return False
        self.console.print(
            f"error: run {self.cfg.run_id} has checkpoints but none reads (moved aside as "
            f"*.corrupt); `mvd-cluster up --run {self.cfg.run_id} --fresh` starts it over from "
            f"step 0; see {self.learner.log_path}",
            style="red",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        return True

    def _loop(self, live: bool, log_every_s: float) -> int:
        t0 = time.monotonic()
        while "learner" not in self.state.alive:
            self._drain()
            if not self.learner.alive:
                return self._learner_exited_at_start()
            if time.monotonic() - t0 > LEARNER_START_TIMEOUT_S or self.stopping.is_set():
                return 1
            time.sleep(0.05)
        learner_done_at: float | None = None
        view = (
            Live(self.table(), console=self.console, refresh_per_second=2, transient=True)
            if live
            else None
        )
        next_line = time.monotonic() + log_every_s
        with view or contextlib.nullcontext():
            while not self.stopping.is_set():
                self._drain()
                self._tend()
                if self.learner.finished and learner_done_at is None:
                    learner_done_at = time.monotonic()
                if learner_done_at is not None:
                    evals_running = any(c.alive for c in self.evaluators)
                    if (
                        not evals_running
                        or time.monotonic() - learner_done_at > FINAL_EVAL_TIMEOUT_S
                    ):
                        break
                if view:
                    view.update(self.table())
                elif time.monotonic() >= next_line:
                    self.console.print(self.progress_line(), highlight=False, soft_wrap=True)
                    next_line += log_every_s
                time.sleep(0.2)
            self._drain()
        if self.failure is not None:
            return 1
        return 0 if self.learner.finished else 130

    def _tend(self) -> None:
        """One round of looking after the children: who went silent, whether the learner is
        back, and restarts of those that exited."""
        now = time.monotonic()
        with self.state.lock:
            beats = dict(self.state.heartbeats)
            progress = self.state.progress
        self._note_silent(beats, progress, now)
        self._note_learner_resumed(beats, progress)
        self._restart_exited(progress, now)

    def _note_silent(self, beats: dict[str, float], progress: Progress | None, now: float) -> None:
        """Report the children alive but silent (no heartbeat for STALE_AFTER_S: hung, or
        frozen by SIGSTOP). The learner's session is the run's router: while it is silent
        nothing reaches the supervisor from anyone, so that is one line, "learner
        unreachable", not one per child; "learner reachable again" says when it is back."""
        for c in sorted(self.children, key=lambda c: c is not self.learner):  # learner first
            last = beats.get(c.name)
            if c.alive and last is not None and now - last > STALE_AFTER_S:
                if not c.stale and (c is self.learner or not self.learner.stale):
                    if c is self.learner:
                        self.console.log(
                            f"learner unreachable: no heartbeat for {now - last:.0f} s (every "
                            "process's messages pass through its router; the others' state "
                            "is unknown until it is back)"
                        )
                    else:
                        self.console.log(f"{c.name} stopped heartbeating {now - last:.0f} s ago")
                c.stale = True
            elif last is not None:
                if c.stale and c is self.learner and c.alive:  # (a dead one: its restart says)
                    steps = f" at env step {progress.env_steps}" if progress else ""
                    self.console.log(f"learner reachable again{steps}: the run goes on")
                c.stale = False

    def _note_learner_resumed(self, beats: dict[str, float], progress: Progress | None) -> None:
        """After a learner restart: "learner resumed at env step S" once its progress comes."""
        back = self._restarted_at is not None and beats.get("learner", 0.0) > self._restarted_at
        if back and progress is not None and self._progress_at > (self._restarted_at or 0.0):
            self.console.log(
                f"learner resumed (restart {self.learner.restarts}) at env step "
                f"{progress.env_steps}, update {progress.updates}"
            )
            self._restarted_at = None

    def _restart_exited(self, progress: Progress | None, now: float) -> None:
        """A child that exited before the run's end starts again after its backoff (1 s
        doubling to MAX_BACKOFF_S, back to 1 s after BACKOFF_RESET_UPTIME_S of uptime), unless
        it is in a crash loop (`_give_up`); one that exited 0 at the end is finished."""
        for c in self.children:
            if c.popen is None or c.alive or c.finished or c.given_up:
                continue
            code = c.popen.returncode
            if c.restart_at is None:
                c.exit_codes.append(code)
                run_over = (progress is not None and progress.done) or self.stopping.is_set()
                if code == 0 and run_over:
                    c.finished = True
                    continue
                if code == 0:  # stopped from outside (a SIGTERM not ours) before the run's end
                    self.console.log(f"{c.name} stopped before the run's end (exit 0)")
                if c is self.learner and self._no_readable_checkpoint():
                    c.finished = True
                    self.stopping.set()
                    continue
                c.quick_crashes = (
                    c.quick_crashes + 1 if now - c.started_at < CRASH_LOOP_UPTIME_S else 0
                )
                if c.quick_crashes >= CRASH_LOOP_CRASHES:
                    self._give_up(c, code)
                    continue
                if now - c.started_at >= BACKOFF_RESET_UPTIME_S:
                    c.backoff_s = 1.0
                c.restart_at = now + c.backoff_s
                self.console.log(
                    f"{c.name} exited with status {code}; restart in {c.backoff_s:.0f} s"
                )
                c.backoff_s = min(c.backoff_s * 2, MAX_BACKOFF_S)
            elif now >= c.restart_at:
                c.restarts += 1
                self.console.log(f"restarting {c.name} (restart {c.restarts})")
                c.start()
                if c is self.learner:
                    self._restarted_at = now

    def _give_up(self, c: Child, code: int) -> None:
        """`c` is in a crash loop: say so with its log's error, and stop the run if it cannot
        go on without it (the learner, or the last actor)."""
        c.given_up = True
        why = _last_error(c.log_path)
        fatal = c is self.learner or (c.role == "actor" and all(a.given_up for a in self.actors))
        self.console.print(
            f"error: {c.name} crashed {c.quick_crashes} times in a row, each within "
            f"{CRASH_LOOP_UPTIME_S:.0f} s of its start (exit status {code}): not restarted "
            f"again{f'; its log says: {why}' if why else ''}; see {c.log_path}"
            + ("; the run stops" if fatal else "; the run goes on without it"),
            style="red",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
        if fatal:
            self.failure = f"{c.name} in a crash loop"
            self.stopping.set()

    def stop(self) -> None:
        """SIGTERM every child, SIGKILL what is left after STOP_TIMEOUT_S (the learner, which
        writes its final checkpoint: LEARNER_STOP_TIMEOUT_S)."""
        for c in self.children:
            c.signal(signal.SIGTERM)
        start = time.monotonic()
        for c in sorted(self.children, key=lambda c: c.role == "learner"):
            if c.popen is not None:
                limit = LEARNER_STOP_TIMEOUT_S if c.role == "learner" else STOP_TIMEOUT_S
                try:
                    c.popen.wait(timeout=max(0.1, start + limit - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.signal(signal.SIGKILL)
                    c.popen.wait(timeout=5)

    def _process_state(self, c: Child, alive: set[str]) -> str:
        code = None if c.popen is None else c.popen.returncode
        if c.finished:
            return "done"
        if c.stale:
            return "SILENT"
        if c.alive:
            return "yes" if c.name in alive else "starting"
        if code is not None and c.restart_at is None:
            return f"stopped ({code})"  # after Ctrl-C / the end: never "yes"
        return "no"

    # -- what people and logs see (deploy/console.py) ---------------------------------------
    def progress_line(self) -> str:
        return console_view.progress_line(self.cfg, self.state)

    def summary(self) -> str:
        return console_view.summary(self.cfg, self.state, self.path, finished=self.learner.finished)

    def table(self) -> Group:
        with self.state.lock:
            alive = set(self.state.alive)
        rows = [(c.name, self._process_state(c, alive), c.restarts) for c in self.children]
        return console_view.table(self.cfg, self.state, rows)


def _last_error(log: Path) -> str:
    """The last line of a log that names an error (the cause under a traceback), on one line."""
    try:
        lines = log.read_text(errors="replace").splitlines()[-200:]
    except OSError:
        return ""
    for line in reversed(lines):
        if "Error" in line or "error" in line or "Address already in use" in line:
            return one_line(line.strip())[:300]
    return ""
