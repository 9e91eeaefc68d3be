"""`mvd-cluster status`: a one-shot view of a live run from any shell (or host)."""

from __future__ import annotations

import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from deploy.runs import access_of, folder_of
from mvd.config import RunConfig
from mvd.runlog import EVAL_COLUMNS, PROGRESS_COLUMNS, CsvLog
from protocol import keys
from protocol.messages import EvalResult, Progress
from protocol.receive import ReceiveCounters, receive
from protocol.session import open_transport


def show_status(cfg: RunConfig, *, wait_s: float = 5.0, console: Console | None = None) -> bool:
    """Print the latest progress, evaluations and live processes; False if nothing answered."""
    console = console or Console()
    run = cfg.run_id
    transport = open_transport(
        cfg.network, "status", wait_s=wait_s, access=access_of(folder_of(cfg.runs_dir, run))
    )
    alive: set[tuple[str, str]] = set()
    try:
        progress_sub = transport.subscribe(keys.progress_key(run), maxsize=4, newest_wins=True)
        eval_sub = transport.subscribe(keys.eval_all_key(run), maxsize=64)

        def on_alive(key: str, up: bool) -> None:
            _, role, pid = keys.parse_alive_key(key)
            (alive.add if up else alive.discard)((role, pid))

        transport.watch_liveliness(keys.alive_all_key(run), on_alive)
        counters = ReceiveCounters()
        progress: Progress | None = None
        deadline = time.monotonic() + wait_s
        while progress is None and time.monotonic() < deadline:
            for msg in receive(progress_sub, None, run, counters, expect=Progress):
                progress = msg
            time.sleep(0.05)
        evals = {
            (m.camera_set, m.fail_schedule or ""): m
            for m in receive(eval_sub, None, run, counters, expect=EvalResult)
        }
    finally:
        transport.close()
    if progress is None:
        eps = ", ".join(cfg.network.connect or cfg.network.listen)
        console.print(
            f"run {run}: no progress received within {wait_s:.0f} s from {eps} (is it running? "
            "check --run, --runs-dir and --connect)"
        )
        return False
    t = Table(title=f"run {run}")
    t.add_column("field")
    t.add_column("value", justify="right")
    t.add_row("task, method", f"{cfg.env.task}, {cfg.agent.method} ({cfg.agent.base})")
    for name in (
        "env_steps",
        "updates",
        "policy_version",
        "replay_size",
        "utd",
        "updates_per_s",
        "policy_lag_avg",
        "learner_wait_s",
        "done",
    ):
        v = getattr(progress, name)
        t.add_row(name, f"{v:.3g}" if isinstance(v, float) else str(v))
    window = _windowed_rate(Path(cfg.runs_dir) / run / "progress.csv")
    if window is not None:  # the message's own rate is over its last 0.5 s: often 0
        t.add_row("env steps/s (30 s)", f"{window:.3g}")
    t.add_row("dropped", ", ".join(f"{k}={v}" for k, v in progress.drops.items()) or "0")
    console.print(t)
    if evals:
        e = Table(title="latest evaluations")
        for col in ("camera set", "cameras failing", "env step", "success", "return"):
            e.add_column(col)
        for (name, fail), r in sorted(evals.items()):
            e.add_row(
                name, fail or "-", str(r.env_step), f"{r.success_rate:.2f}", f"{r.mean_return:.1f}"
            )
        console.print(e)
    console.print("processes alive: " + ", ".join(sorted(f"{r}/{p}" for r, p in alive)))
    return True


def _windowed_rate(path: Path) -> float | None:
    """progress.csv's latest windowed ingest rate, where the run folder is on this host."""
    if not path.is_file():
        return None
    with path.open("rb") as f:  # the last rows only: a long run's file is large
        f.seek(max(0, f.seek(0, 2) - 8192))
        tail = f.read().decode(errors="replace").splitlines()
        f.seek(0)
        header = f.readline().decode().strip().split(",")
    if "ingest_steps_per_s_window" not in header or len(tail) < 2:
        return None
    value = tail[-1].split(",")[header.index("ingest_steps_per_s_window")]
    try:
        return float(value)
    except ValueError:
        return None


def show_finished(cfg: RunConfig, folder: Path, *, console: Console | None = None) -> None:
    """What a run that is not running left in its folder: steps, the latest and best success
    per camera set and failure schedule, how to go on."""
    console = console or Console(highlight=False, soft_wrap=True)
    rows = CsvLog(folder / "progress.csv", PROGRESS_COLUMNS).read()
    steps = int(float(rows[-1]["env_steps"])) if rows else 0
    state = "finished" if steps >= cfg.total_steps else "stopped"
    console.print(
        f"run {cfg.run_id} is not running (no live supervisor or learner holds its lock in "
        f"{folder}): {state} at {steps:,}/{cfg.total_steps:,} env steps; folder {folder}"
    )
    last: dict[tuple[str, str], dict[str, str]] = {}
    best: dict[tuple[str, str], dict[str, str]] = {}
    for r in CsvLog(folder / "eval.csv", EVAL_COLUMNS).read():
        key = (r["camera_set"], r.get("fail_schedule") or "")
        last[key] = r
        if key not in best or float(r["success_rate"]) > float(best[key]["success_rate"]):
            best[key] = r
    for key in sorted(last):
        name = key[0] + (f" (failing {key[1]})" if key[1] else "")
        b, la = best[key], last[key]
        console.print(
            f"  {name}: best success {float(b['success_rate']):.2f} at {b['env_step']} steps, "
            f"last {float(la['success_rate']):.2f} at {la['env_step']}"
        )
    go_on = f"mvd-cluster up --run {cfg.run_id} --runs-dir {cfg.runs_dir}"
    more = f" --steps {2 * cfg.total_steps}" if state == "finished" else ""
    console.print(f"{'train on' if more else 'resume'}: {go_on}{more}")
