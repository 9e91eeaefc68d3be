"""`mvd-cluster status`: a one-shot view of a live run from any shell (or host)."""

from __future__ import annotations

import time

from rich.console import Console
from rich.table import Table

from learner.process import open_transport
from mvd.config import RunConfig
from protocol import keys
from protocol.messages import EvalResult, Progress
from protocol.receive import ReceiveCounters, receive


def show_status(cfg: RunConfig, *, wait_s: float = 5.0, console: Console | None = None) -> bool:
    """Print the latest progress, evaluations and live processes; False if nothing answered."""
    console = console or Console()
    run = cfg.run_id
    transport = open_transport(cfg.network, "status", wait_s=wait_s)
    alive: set[tuple[str, str]] = set()
    try:
        progress_sub = transport.subscribe(keys.progress_key(run), maxsize=4)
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
                assert isinstance(msg, Progress)
                progress = msg
            time.sleep(0.05)
        evals = {
            m.camera_set: m
            for m in receive(eval_sub, None, run, counters)
            if isinstance(m, EvalResult)
        }
    finally:
        transport.close()
    if progress is None:
        console.print(f"run {run}: no progress received within {wait_s:.0f} s (is it running?)")
        return False
    t = Table(title=f"run {run}")
    t.add_column("field")
    t.add_column("value", justify="right")
    for name in ("env_steps", "updates", "policy_version", "replay_size", "utd",
                 "ingest_steps_per_s", "updates_per_s", "policy_lag_avg", "learner_wait_s",
                 "done"):  # fmt: skip
        v = getattr(progress, name)
        t.add_row(name, f"{v:.3g}" if isinstance(v, float) else str(v))
    t.add_row("dropped", ", ".join(f"{k}={v}" for k, v in progress.drops.items()) or "0")
    console.print(t)
    if evals:
        e = Table(title="latest evaluations")
        for col in ("camera set", "env step", "success", "return"):
            e.add_column(col)
        for name, r in sorted(evals.items()):
            e.add_row(name, str(r.env_step), f"{r.success_rate:.2f}", f"{r.mean_return:.1f}")
        console.print(e)
    console.print("processes alive: " + ", ".join(sorted(f"{r}/{p}" for r, p in alive)))
    return True
