"""`mvd-cluster study run`: advance a study (experiments/study.py) for at most `--for`, then stop.

The design in full: docs/design/experiments.study_run.md.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from deploy.runs import free_port
from deploy.supervisor import nice_session
from experiments.launch import spawn_run
from experiments.records import RunRecord, now_iso
from experiments.study import (
    Entry,
    Study,
    decide_extension,
    extension_due,
    extension_inputs,
    next_runs,
    own_camera_set,
    own_success,
    plan,
    resume_action,
    run_config,
    still_to_go,
    up_args,
)
from experiments.study_carry import CarryError, drop_carry, read_carry, restore_carry
from experiments.study_pace import MeasuredPaces, measured_paces, projection_lines, seconds_left_of
from experiments.study_state import (
    ROOT,
    StudyState,
    git_info,
    has_checkpoint,
    load_state,
    new_state,
    read_steps,
    sync_runs,
    update_statuses,
)
from mvd.config import ConfigError
from mvd.hardware import cpu_model
from mvd.runlog import EVAL_COLUMNS, CsvLog
from runtime.locks import lock_holder

POLL_S = 1.0
CARRY_WAIT_S = 300.0
"""The longest a slice waits for a run's carry to be written when the run stops."""
MIN_STOP_WAIT_S = 15.0
KILL_AFTER_S = 10.0
SAVE_EVERY_S = 10.0
PACES_EVERY_S = 600.0
"""How often a slice that backfills measures its runs' paces again (progress.csv)."""


class StudyBusyError(RuntimeError):
    """Another `study run` holds the state directory."""


def compute_precision(study: Study, e: Entry, runs_dir: Path) -> str:
    """The dtype the run's learner computes in on this machine (`agent.precision` resolved)."""
    from mvd.kernels import resolve_precision

    agent = run_config(study, e, runs_dir=runs_dir).agent
    try:
        return resolve_precision(agent.precision, agent.device)
    except ConfigError as err:  # the learner will refuse it with the same message
        return f"invalid: {err}"


def nice_prefix(target: int, own: int) -> list[str]:
    """The `nice -n K` that runs a child at nice `target` from a process at nice `own` (`nice`
    adds to the caller's value: a study runner started niced would otherwise give its runs the
    sum, clamped at 19, and leave `up` no room to run its learner first); [] at or above it."""
    more = target - own
    return ["nice", "-n", str(more)] if more > 0 else []


@contextlib.contextmanager
def state_lock(state_dir: Path) -> Iterator[None]:
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / "lock"
    with path.open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            raise StudyBusyError(f"another `study run` (pid {holder}) holds {path}") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_processes(config_path: Path) -> list[int]:
    """Pids of live processes with `config_path` among their arguments (a run's roles)."""
    needle = str(config_path).encode()
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if needle in argv:
            out.append(int(proc.name))
    return out


def _signal_tree(pid: int, config_path: Path, sig: int) -> None:
    """`sig` to `up`'s process group and to every process of the run (each role runs in a
    session of its own, so the group of `up` does not hold them)."""
    for p in [pid, *run_processes(config_path)]:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p, sig)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(p, sig)


@dataclass
class Active:
    entry: Entry
    proc: subprocess.Popen[bytes]
    record: dict[str, Any]
    """The run's slice record (in its RunRecord.slices)."""
    config_path: Path
    t0: float
    stop_sent: float | None = None
    term_sent: float | None = None
    killed: bool = False


class SliceRunner:
    def __init__(
        self,
        study: Study,
        *,
        state_dir: Path,
        results_dir: Path,
        for_s: float,
        restart: Sequence[str] = (),
        why: str = "",
        console: Console | None = None,
        code_version: Callable[[], str] | None = None,
        python: str = sys.executable,
    ) -> None:
        self.study = study
        self.state_dir = state_dir.expanduser().resolve()
        self.runs_dir = self.state_dir / "runs"
        self.results_dir = results_dir
        self.for_s = for_s
        self.restart = list(dict.fromkeys(restart))
        self.why = why
        """Why the --restart runs start over (recorded with the restart; the report shows it)."""
        self.console = console or Console(highlight=False, soft_wrap=True)
        if code_version is None:
            from mvd.golden import code_version as code_version_of_golden

            code_version = code_version_of_golden
        try:
            self.version = code_version()
        except (OSError, ValueError, KeyError) as e:  # golden.json missing or unreadable
            raise RuntimeError(f"cannot read the golden checksums (mvd/golden.json): {e}") from e
        self.commit, self.dirty = git_info()
        self.python = python
        self.active: list[Active] = []
        self.failed: set[str] = set()
        self.stopping = False
        self._paces: tuple[float, MeasuredPaces] | None = None
        self._carrying: dict[str, subprocess.Popen[bytes]] = {}
        """Carries being written (`study_carry` subprocesses), by run."""
        self._carried_at: dict[str, int] = {}
        """Env steps of each run's newest carry (written or found), by run."""
        self.state: StudyState

    # -- before anything starts ----------------------------------------------------------------
    def prepare(self) -> StudyState:
        """Load (or recreate) the state, apply --restart, refuse runs across a code change."""
        known = self.study.run_ids()
        for rid in self.restart:
            if rid not in known:
                raise ConfigError(
                    f"--restart={rid!r} is invalid: allowed one of {', '.join(known)}"
                )
        state = load_state(self.state_dir)
        if state is None:
            snapshot = load_state(self.results_dir)
            state = new_state(self.study, snapshot, self._restore_carries(snapshot))
        sync_runs(state, self.study)
        for rid in self.restart:
            self._restart(
                state, state.runs[rid], f"--restart: {self.why}" if self.why else "--restart"
            )
        sync_runs(state, self.study)
        for rid, rec in state.runs.items():
            folder = self.runs_dir / rid
            if folder.is_dir():
                rec.steps = read_steps(folder)
        refused: list[tuple[str, str | None]] = []
        for e, status in plan(self.study, state.views(), state.extend):
            rec = state.runs[e.run_id]
            if status in ("done", "held", "skipped") or e.run_id in {r for r, _ in refused}:
                continue
            started = has_checkpoint(self.runs_dir / e.run_id)
            act = resume_action(
                started=started, trained_under=rec.code_version, current=self.version, restart=False
            )
            if act == "refuse":
                refused.append((e.run_id, rec.code_version))
        if refused:
            which = ", ".join(f"{r} (trained under {v})" for r, v in refused)
            raise ConfigError(
                f"code_version() is {self.version} (the golden checksums of the update changed): "
                f"refusing to resume {which}; pass --restart RUN to start a run over, or run the "
                "code it was trained with"
            )
        return state

    def _restore_carries(self, snapshot: StudyState | None) -> dict[str, tuple[int, str]]:
        """The state directory is gone: make the run folder of each unfinished run with a carry
        (of the code version it trained under, or this code's for a run the snapshot has not
        seen start) from it; run -> (the env steps it goes on from, its code version)."""
        if snapshot is None or not self.study.carry_every:
            return {}
        out = {}
        for rid, rec in snapshot.runs.items():
            if rec.finished_at > 0:
                continue
            version = rec.code_version or self.version
            try:
                carry = restore_carry(self.results_dir, rid, self.runs_dir / rid, version)
            except (CarryError, OSError) as e:
                self.console.print(f"study {self.study.name}: {rid}: {e}: it starts over")
                continue
            if carry is not None:
                out[rid] = (carry.env_steps, carry.code_version)
                self.console.print(
                    f"study {self.study.name}: {rid} goes on from its carry at "
                    f"{carry.env_steps:,} env steps (the state had {rec.steps:,}; the replay, "
                    "the target networks' lag and Adam's moments start over)"
                )
        return out

    def _restart(self, state: StudyState, rec: RunRecord, why: str) -> None:
        folder = self.runs_dir / rec.run_id
        moved = ""
        if folder.exists():
            dest = self.state_dir / "discarded" / f"{rec.run_id}-{time.strftime('%Y%m%d-%H%M%S')}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            folder.rename(dest)
            moved = str(dest)
        rec.restarts.append(
            {
                "time": now_iso(),
                "why": why,
                "steps": rec.steps,
                "code_version": rec.code_version,
                "moved_to": moved,
                "wall_s": rec.wall_s,
            }
        )
        state.note(f"{rec.run_id} started over ({why}) at {rec.steps:,} steps")
        if state.extension is not None and rec.run_id in {
            e.run_id for e in extension_inputs(self.study)
        }:
            state.extension = None  # its inputs change: decide again
        rec.reset()

    # -- the slice ----------------------------------------------------------------------------
    def run(self) -> int:
        """Advance the study; returns 0, or 1 when a run failed."""
        with state_lock(self.state_dir):
            self.state = self.prepare()
            t0 = time.monotonic()
            self.deadline = t0 + self.for_s
            self.slice: dict[str, Any] = {
                "start": now_iso(),
                "for_s": self.for_s,
                "commit": self.commit,
                "dirty": self.dirty,
                "code_version": self.version,
                "runs": [],
                "host": socket.gethostname(),
                "cpu": cpu_model(),
            }
            self.state.slices.append(self.slice)
            self._save()
            self.console.print(self._cost_line())
            handlers = {
                s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)
            }
            try:
                why = self._loop()
            finally:
                self._stop_all(self.deadline if not self.stopping else None)
                for s, h in handlers.items():
                    signal.signal(s, h)
                self.slice["end"] = now_iso()
                self.slice.setdefault("ended_by", "error")
                self._save()
            self.slice["ended_by"] = why
            self._save()
            self.console.print(f"study {self.study.name}: slice ended ({why}); {self._summary()}")
            return 1 if self.failed else 0

    def _cost_line(self) -> str:
        """What is left of the study: its runs' env steps and updates, and the updates' time at
        this machine's measured pace (deploy/cost.py: one probe per update shape, cached)."""
        from deploy.cost import total_line

        todo = [
            (
                run_config(self.study, e, runs_dir=self.runs_dir),
                self.state.runs[e.run_id].steps if e.run_id in self.state.runs else 0,
            )
            for e in still_to_go(self.study, self.state.views(), self.state.extend)
        ]
        line = total_line(f"study {self.study.name}", todo, say=self.console.print)
        paces = self.paces(time.monotonic())
        return "\n".join([line, *projection_lines(self.study, self.state, paces)[:1]])

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.stopping = True

    def _loop(self) -> str:
        view = None
        if self.console.is_terminal:
            view = Live(self._table(), console=self.console, refresh_per_second=1)
        last_line = last_save = 0.0
        with view or contextlib.nullcontext():
            while True:
                self._poll()
                self._maybe_decide()
                now = time.monotonic()
                if self.stopping:
                    return "signal"
                if now >= self.deadline - self.study.slice.stop_margin_s:
                    return "deadline"
                self._launch_next(now)
                if not self.active:
                    views, extend = self.state.views(), self.state.extend
                    left = next_runs(
                        self.study, views, extend, (), self.study.parallel, self.failed
                    )
                    return "no time left for the next run" if left else "nothing left to run"
                if view is not None:
                    view.update(self._table())
                elif now - last_line >= self.study.slice.progress_every_s:
                    self.console.print(self._line(), markup=False)
                    last_line = now
                if now - last_save >= SAVE_EVERY_S:
                    self._save()
                    last_save = now
                time.sleep(POLL_S)

    def _launch_next(self, now: float) -> None:
        left = self.deadline - now
        if left < self.study.slice.min_run_s + self.study.slice.stop_margin_s:
            return
        slots = self.study.parallel - len(self.active)
        if slots <= 0:
            return
        active = {a.entry.run_id for a in self.active}
        views, extend = self.state.views(), self.state.extend
        ends = seconds_left_of(self.study, self.paces(now), views) if self.study.backfill else None
        in_order = next_runs(self.study, views, extend, active, slots, self.failed)
        chosen = in_order
        if ends is not None:  # backfill: the runs not in `in_order` are the backfilled ones
            chosen = next_runs(self.study, views, extend, active, slots, self.failed, ends)
        for e in chosen:
            if e not in in_order:
                self.console.print(
                    f"backfill: {e.run_id} is projected to end before the solo run next in "
                    "line could start",
                    markup=False,
                )
            self._launch(e)

    def paces(self, now: float) -> MeasuredPaces:
        """The runs' measured paces (experiments/study_pace.py), read again every
        `PACES_EVERY_S`."""
        if self._paces is None or now - self._paces[0] >= PACES_EVERY_S:
            paces = measured_paces(self.study, self.state, self.state_dir, self.results_dir)
            self._paces = (now, paces)
        return self._paces[1]

    def _launch(self, e: Entry) -> None:
        rec = self.state.runs[e.run_id]
        folder = self.runs_dir / e.run_id
        act = resume_action(
            started=has_checkpoint(folder),
            trained_under=rec.code_version,
            current=self.version,
            restart=False,
        )
        if act == "start":
            if rec.steps or rec.finished_at or folder.exists():  # a trajectory without checkpoint
                self._restart(self.state, rec, "no checkpoint to resume from")
            rec.code_version = self.version
        elif act == "refuse":  # prepare() refused these already; defensive
            self.failed.add(e.run_id)
            return
        listen = f"tcp/127.0.0.1:{free_port()}"
        args = up_args(self.study, e, runs_dir=self.runs_dir, listen=listen)
        nice = nice_prefix(self.study.nice, os.getpriority(os.PRIO_PROCESS, 0))
        cmd = [*nice, self.python, "-m", "deploy.cli", "up", *args]
        log_path = self.state_dir / "logs" / f"{e.run_id}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "start": now_iso(),
            "commit": self.commit,
            "dirty": self.dirty,
            "code_version": self.version,
            "target": e.steps,
            "steps_from": rec.steps,
            "listen": listen,
            "action": act,
            "log": str(log_path),
            "precision": compute_precision(self.study, e, self.runs_dir),
        }
        rec.slices.append(record)
        self.slice["runs"].append(e.run_id)
        with log_path.open("ab") as log:
            log.write(f"\n== {now_iso()} study {self.study.name}: {' '.join(cmd)}\n".encode())
            log.flush()
            # its own session: Ctrl-C at the terminal reaches the study, which decides
            proc = spawn_run(cmd, log, own_session=True)
        nice_session(proc.pid, self.study.nice)  # `nice` alone ranks it only within its session
        config_path = folder / "config.json"  # what `up` writes and its roles get as --config
        self.active.append(Active(e, proc, record, config_path, time.monotonic()))
        what = "start" if act == "start" else "resume"
        self.console.print(
            f"{what} {e.run_id} at {rec.steps:,} -> {e.steps:,} env steps (log {log_path})",
            markup=False,
        )
        self._save()

    def _poll(self) -> None:
        for a in list(self.active):
            rec = self.state.runs[a.entry.run_id]
            rec.steps = max(rec.steps, read_steps(self.runs_dir / a.entry.run_id))
            if a.proc.poll() is None:
                self._maybe_carry(a.entry.run_id, rec)
                continue
            self.active.remove(a)
            self._finish(a, rec)

    # -- carries (experiments/study_carry.py) --------------------------------------------------
    def _spawn_carry(self, rid: str, code_version: str) -> None:
        """Write the run's carry from its newest checkpoint newer than the last carry, in a
        `study_carry` subprocess (torch stays out of this process)."""
        folder, out = str(self.runs_dir / rid), str(self.results_dir)
        cmd = [sys.executable, "-m", "experiments.study_carry", folder, out]
        self._carrying[rid] = subprocess.Popen(
            [*cmd, "--code-version", code_version],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )

    def _reap_carry(self, rid: str, wait: float = 0.0) -> None:
        """Say how a run's carry subprocess ended, once it has (waiting up to `wait` s)."""
        proc = self._carrying.get(rid)
        if proc is None or (wait <= 0 and proc.poll() is None):
            return
        try:
            out, _ = proc.communicate(timeout=max(wait, 1.0))
        except subprocess.TimeoutExpired:
            return
        del self._carrying[rid]
        text = out.decode(errors="replace").strip()
        if proc.returncode != 0:
            text = f"{rid}: writing its carry failed (exit {proc.returncode}): {text[-800:]}"
        if text:
            self.console.print(text, markup=False)

    def _maybe_carry(self, rid: str, rec: RunRecord) -> None:
        """Once per `carry_every` env steps of a running run: its carry, in the background."""
        every = self.study.carry_every
        if not every or rec.code_version is None:
            return
        if rid in self._carrying:
            self._reap_carry(rid)
            return
        if rid not in self._carried_at:
            c = read_carry(self.results_dir, rid)
            same = c is not None and c.code_version == rec.code_version
            self._carried_at[rid] = c.env_steps if c is not None and same else -every
        if rec.steps < self._carried_at[rid] + every:
            return
        self._carried_at[rid] = rec.steps
        # due by the run's progress; the newest checkpoint is a few minutes behind it, so the
        # carry is of whatever checkpoint is newer than the last carry (not `every` past it:
        # that skipped the carry when the checkpoint had not got there yet)
        self._spawn_carry(rid, rec.code_version)

    def _carry_at_stop(self, rid: str, rec: RunRecord, done: bool) -> None:
        """A run ended: its carry from the final checkpoint (waited for), or, done, none."""
        if not self.study.carry_every:
            return
        if done:
            self._reap_carry(rid, wait=CARRY_WAIT_S)
            if drop_carry(self.results_dir, rid):
                self.console.print(f"{rid}: finished, its carry removed", markup=False)
            return
        if rec.code_version is None or not has_checkpoint(self.runs_dir / rid):
            return
        self._reap_carry(rid, wait=CARRY_WAIT_S)
        if rid in self._carrying:  # the one in the background hangs: leave it
            return
        self._spawn_carry(rid, rec.code_version)
        self._reap_carry(rid, wait=CARRY_WAIT_S)

    def _finish(self, a: Active, rec: RunRecord) -> None:
        code = a.proc.returncode
        rec.steps = read_steps(self.runs_dir / a.entry.run_id)
        if a.killed:  # the roles may linger without their supervisor
            _signal_tree(a.proc.pid, a.config_path, signal.SIGKILL)
        a.record.update(end=now_iso(), steps_to=rec.steps, exit=code)
        # 2: `up` refused to resume a run already at its budget (stopped there by the end of
        # the last slice): nothing is left to do.
        if code in (0, 2) and rec.steps >= a.entry.steps:
            rec.finished_at = max(rec.finished_at, a.entry.steps)
            outcome = "done"
        elif a.stop_sent is not None:
            outcome = "killed" if a.killed else "stopped"
        else:
            outcome = "failed"
            self.failed.add(a.entry.run_id)
        a.record["outcome"] = outcome
        if outcome != "failed":
            self._carry_at_stop(a.entry.run_id, rec, done=outcome == "done")
        style = {"done": "green", "failed": "red"}.get(outcome, "yellow")
        self.console.print(
            f"[{style}]{outcome}[/] {a.entry.run_id} at {rec.steps:,}/{a.entry.steps:,} env "
            f"steps (exit {code}, {time.monotonic() - a.t0:.0f} s)"
            + (f"; log {a.record['log']}" if outcome == "failed" else "")
        )
        self._save()

    def _maybe_decide(self) -> None:
        ext = self.study.extend
        if ext is None or not extension_due(self.study, self.state.views(), self.state.extend):
            return
        successes: dict[str, float | None] = {}
        for e in extension_inputs(self.study):
            path = self.runs_dir / e.run_id / "eval.csv"
            if not path.is_file():  # finished on a machine whose state is gone: its report copy
                path = self.results_dir / "runs" / e.run_id / "eval.csv"
            rows = CsvLog(path, EVAL_COLUMNS).read()
            eval_every = run_config(self.study, e, runs_dir=self.runs_dir).evaluator.eval_every
            successes[e.run_id] = own_success(
                rows,
                own_camera_set(e.method),
                up_to=e.steps,
                eval_every=eval_every,
                measure=ext.measure,
            )
        extend = decide_extension(ext, successes)
        self.state.extension = {
            "extend": extend,
            "successes": successes,
            "decided": now_iso(),
            "measure": ext.measure,
            "below": ext.below,
            "at_steps": self.study.steps,
            "to_steps": ext.steps,
        }
        sync_runs(self.state, self.study)
        shown = ", ".join(f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in successes.items())
        verdict = f"extend to {ext.steps:,} steps" if extend else "no extension"
        self.state.note(f"extension rule (below {ext.below} on own cameras): {shown}: {verdict}")
        self.console.print(f"extension rule: {shown}: {verdict}", markup=False)
        self._save()

    def _stop_all(self, deadline: float | None) -> None:
        """SIGINT every run; SIGTERM what is alive at `deadline` (at least MIN_STOP_WAIT_S
        later; Ctrl-C: `stop_margin_s` later), SIGKILL KILL_AFTER_S after that."""
        if not self.active:
            return
        now = time.monotonic()
        for a in self.active:
            a.stop_sent = now
            with contextlib.suppress(ProcessLookupError):
                os.killpg(a.proc.pid, signal.SIGINT)
        grace = self.study.slice.stop_margin_s if deadline is None else deadline - now
        term_at = now + max(MIN_STOP_WAIT_S, grace)
        names = ", ".join(a.entry.run_id for a in self.active)
        self.console.print(f"stopping {names} (final checkpoint)", markup=False)
        while self.active:
            now = time.monotonic()
            for a in self.active:
                if a.proc.poll() is not None:
                    continue
                if a.term_sent is None and now >= term_at:
                    self.console.print(f"{a.entry.run_id}: still running; SIGTERM", markup=False)
                    _signal_tree(a.proc.pid, a.config_path, signal.SIGTERM)
                    a.term_sent = now
                elif a.term_sent is not None and now >= a.term_sent + KILL_AFTER_S:
                    self.console.print(f"{a.entry.run_id}: SIGKILL", markup=False)
                    _signal_tree(a.proc.pid, a.config_path, signal.SIGKILL)
                    a.killed = True
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        a.proc.wait(timeout=30)
            self._poll()
            time.sleep(0.2)

    # -- output ---------------------------------------------------------------------------------
    def _save(self) -> None:
        update_statuses(self.state, self.study, {a.entry.run_id for a in self.active}, self.failed)
        self.state.save(self.state_dir)

    def _summary(self) -> str:
        update_statuses(self.state, self.study, {a.entry.run_id for a in self.active}, self.failed)
        counts: dict[str, int] = {}
        for rid in self.study.run_ids():
            s = self.state.runs[rid].status
            counts[s] = counts.get(s, 0) + 1
        return ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))

    def _line(self) -> str:
        left = max(0.0, self.deadline - time.monotonic())
        parts = []
        for a in self.active:
            steps = self.state.runs[a.entry.run_id].steps
            rate, eta = self._rate(a)
            parts.append(
                f"{a.entry.run_id} {steps:,}/{a.entry.steps:,} ({rate:.1f} steps/s, ETA "
                + ("?" if eta is None else _left(eta))
                + ")"
            )
        return (
            f"study {self.study.name} | {_left(left)} left | "
            + ("; ".join(parts) or "idle")
            + f" | {self._summary()}"
        )

    def _table(self) -> Table:
        left = max(0.0, self.deadline - time.monotonic())
        t = Table(title=f"study {self.study.name}: {_left(left)} left in this slice")
        for col in ("run", "status", "env steps", "target", "steps/s", "ETA"):
            t.add_column(col, justify="left" if col in ("run", "status") else "right")
        update_statuses(self.state, self.study, {a.entry.run_id for a in self.active}, self.failed)
        running = {a.entry.run_id: a for a in self.active}
        for rid in self.study.run_ids():
            rec = self.state.runs[rid]
            rate, eta = "", ""
            if rid in running:
                r, to_go = self._rate(running[rid])
                rate, eta = f"{r:.1f}", "?" if to_go is None else _left(to_go)
            t.add_row(rid, rec.status, f"{rec.steps:,}", f"{rec.target:,}", rate, eta)
        return t

    def _rate(self, a: Active) -> tuple[float, float | None]:
        """Env steps per second of a run in this slice, and the seconds to its target."""
        steps = self.state.runs[a.entry.run_id].steps
        rate = (steps - int(a.record["steps_from"])) / max(1.0, time.monotonic() - a.t0)
        return rate, (a.entry.steps - steps) / rate if rate > 0 else None


def _left(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def run_study_slice(
    study: Study,
    *,
    state_dir: Path,
    results_dir: Path,
    for_s: float,
    restart: Sequence[str] = (),
    why: str = "",
    console: Console | None = None,
) -> int:
    runner = SliceRunner(
        study,
        state_dir=state_dir,
        results_dir=results_dir,
        for_s=for_s,
        restart=restart,
        why=why,
        console=console,
    )
    return runner.run()


def dry_run_lines(study: Study, *, state_dir: Path, results_dir: Path) -> list[str]:
    """The schedule with each entry's status, and the command of the next runs (nothing runs)."""
    state = load_state(state_dir) or new_state(study, load_state(results_dir))
    sync_runs(state, study)
    lines = [f"study {study.name}: state {state_dir}"]
    # a slice running now: its runs are running, and a second `study run` is refused
    holder = lock_holder(state_dir / "lock")
    active = (
        {r for r, rec in state.runs.items() if rec.status == "running"}
        if holder is not None
        else set()
    )
    schedule = plan(study, state.views(), state.extend, active)
    solo = sorted({e.run_id for e, st in schedule if st == "running" and e.method in study.solo})
    for e, status in schedule:
        why = f" ({study.held[e.method]})" if status == "held" else ""
        if status == "ready" and solo:  # nothing starts beside a solo run (`next_runs`)
            why = f" (after {', '.join(solo)}, which runs solo)"
        ext = " [extension]" if e.extension else ""
        lines.append(f"  {e.run_id} -> {e.steps:,} steps{ext}: {status}{why}")
    if holder is not None:
        lines.append(
            f"a slice is running now (`study run`, pid {holder or '?'}): a second one is refused "
            "until it ends"
        )
    else:
        for e in next_runs(study, state.views(), state.extend, (), study.parallel):
            args = up_args(
                study, e, runs_dir=state_dir / "runs", listen="tcp/127.0.0.1:<free port>"
            )
            lines.append(f"next: mvd-cluster up {' '.join(args)}")
    paces = measured_paces(study, state, state_dir, results_dir)
    return lines + projection_lines(study, state, paces)


def slurm_lines(study: Study, *, state_dir: Path, results_dir: Path) -> list[str]:
    """An sbatch line of deploy/slurm/mvd-cluster.sbatch for each run of the schedule not yet
    finished, in order, its run folder in the study's (so that `study report` and the next
    `study run` see it). An extension is decided only once its inputs are finished: run
    `study run --slurm` again then."""
    from deploy.runs import folder_of

    state = load_state(state_dir) or new_state(study, load_state(results_dir))
    sync_runs(state, study)
    runs = state_dir / "runs"
    lines = [f"# study {study.name}: one job per run (submit from the repository root)"]
    for e, status in plan(study, state.views(), state.extend):
        if status in ("done", "held", "skipped"):
            continue
        if status == "waiting":
            lines.append(
                f"# {e.run_id} -> {e.steps:,} steps: waiting on the runs before it "
                "(`study run --slurm` again once they are done)"
            )
            continue
        args = up_args(study, e, runs_dir=runs, listen="-")
        keep: list[str] = []
        i = 0
        while i < len(args):  # the script names the run, its folder and the endpoints itself
            if args[i] in ("--run", "--runs-dir", "--listen", "--actors"):
                i += 2
                continue
            if args[i] != "--no-live":
                keep.append(args[i])
            i += 1
        actors = study.actors if study.actors is not None else 2
        resume = " (resumes)" if (folder_of(runs, e.run_id) / "config.json").is_file() else ""
        lines.append(f"# {e.run_id} -> {e.steps:,} steps{resume}")
        lines.append(
            f"MVD_RUN={e.run_id} MVD_RUNS_DIR={runs} MVD_ACTORS={actors} sbatch "
            f"--job-name={e.run_id} deploy/slurm/mvd-cluster.sbatch {shlex.join(keep)}"
        )
    return lines


__all__ = [
    "SliceRunner",
    "StudyBusyError",
    "dry_run_lines",
    "run_processes",
    "run_study_slice",
    "slurm_lines",
    "state_lock",
]
