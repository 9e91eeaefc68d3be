"""What a learning study's update costs on this machine, and so how far a study slice gets.

    .venv/bin/python benchmarks/bench_study_pace.py [--write-md] [--size 32] [--steps 30000]
    .venv/bin/python benchmarks/bench_study_pace.py --render --write-md   # from the saved JSON

The study (`studies/panda-reach-cpu.toml`) trains at batch 128 and update-to-data 1, so its
pace is the learner update's. The update's speed depends on the CPU far more than on anything
else here: a CPU with AMX or AVX512-BF16 computes the convs in bf16 (`agent.precision='auto'`
takes it), an AVX2-only one in fp32 only (`mvd.kernels.resolve_precision`). This times, in fresh
interpreters with the launcher's malloc settings, the study's two kinds of update (Panda Reach,
the paper's networks: SAC-AE + decoder + MVD on 3 cameras, and single-camera SAC-AE) in every
precision this CPU computes, on 1 and 2 torch threads; then the study's own arrangement (an MVD
and a single-camera learner side by side, one thread each: `parallel = 2`), both timed over the
same window after both warmed up. From that it projects the update hours of one 30,000-step run
(rendering and evaluation come on top). `--size N` times the same networks on N-px frames (the
small study's; VIB is timed there too), with its own JSON and section. Results:
benchmarks/results/study_pace.json (study_pace_<N>px.json); Markdown on stdout (`--write-md`:
BENCHMARKS.md's section).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import cpu_model, machine, measured_or_saved, publish  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "study_pace.json"
SECTION = "## Study pace on this machine (benchmarks/bench_study_pace.py, issue 14)"
TUNED = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
CAMERAS = ("first_person", "third_person_front", "third_person_side")
RUN_STEPS = 30_000
"""Env steps (= updates at UTD 1, less the 1,000 initial ones: ignored) of one study run."""


# -- worker: one learner's updates in this interpreter -----------------------------------------


def _agent(method: str, precision: str, threads: int, layout: str, size: int) -> tuple[Any, Any]:
    from dataclasses import replace

    import torch

    from mvd.agents import make_agent
    from mvd.config import preset
    from mvd.types import ObsSpec, random_batch

    torch.set_num_threads(threads)
    cfg = replace(preset("panda-reach").agent, batch_size=128, threads=threads)
    cfg = replace(
        cfg,
        precision=precision,  # type: ignore[arg-type]
        method=method,  # type: ignore[arg-type]
        channels_last=layout == "channels_last",
    )
    spec = ObsSpec(CAMERAS if method != "single" else CAMERAS[:1], (3, size, size), 3)
    return make_agent(cfg, spec, seed=0), random_batch(spec, 128, 0, reward_shift=-1.0)


def worker(
    method: str,
    precision: str,
    threads: int,
    layout: str,
    updates: int,
    window_s: float,
    size: int = 84,
) -> None:
    """Two warm-up updates, then `updates` timed ones; with `window_s` > 0, print 'ready', wait
    for a line on stdin and time whole update pairs (the odd/even cycle) for that long."""
    agent, batch = _agent(method, precision, threads, layout, size)
    for _ in range(2):
        agent.update(batch)
    if window_s > 0:
        print(json.dumps({"ready": True}), flush=True)
        sys.stdin.readline()
    n, t0 = 0, time.perf_counter()
    while (n < updates) if window_s <= 0 else (n < 2 or time.perf_counter() - t0 < window_s):
        agent.update(batch)
        agent.update(batch)
        n += 2
    s = (time.perf_counter() - t0) / n
    print(json.dumps({"s_per_update": s, "updates": n, "precision": agent.precision}), flush=True)


# -- orchestrator ---------------------------------------------------------------------------------


def _spawn(
    method: str,
    precision: str,
    threads: int,
    updates: int,
    window_s: float,
    layout: str = "channels_last",
    size: int = 84,
) -> Any:
    env = {k: v for k, v in os.environ.items() if k not in TUNED} | TUNED
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        method,
        precision,
        str(threads),
        layout,
        str(updates),
        str(window_s),
        str(size),
    ]
    return subprocess.Popen(
        cmd, env=env, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )


def _last(p: Any) -> dict[str, Any]:
    out, _ = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"worker failed ({p.returncode}): {p.args}")
    return dict(json.loads(out.strip().splitlines()[-1]))


def measure(
    updates: int, window_s: float, size: int = 84, steps: int = RUN_STEPS
) -> dict[str, Any]:
    from rich.progress import Progress

    from mvd import kernels

    precisions = ["float32", *(["bfloat16"] if kernels._CPU_BF16 else [])]
    alone = [
        (m, p, t, "channels_last") for p in precisions for m in ("mvd", "single") for t in (2, 1)
    ]
    alone.append(("mvd", "float32", 2, "nchw"))  # the layout question, in fp32
    if size != 84:
        alone.append(("vib", precisions[-1], 1, "channels_last"))
    rows: list[dict[str, Any]] = []
    pairs: dict[str, dict[str, Any]] = {}
    with Progress() as progress:
        task = progress.add_task("updates", total=len(alone) + len(precisions))
        for m, p, t, lay in alone:
            progress.update(task, description=f"{m} {p} {t} thread(s) {lay}")
            r = _last(_spawn(m, p, t, updates, 0.0, lay, size))
            rows.append({"method": m, "precision": p, "threads": t, "layout": lay, **r})
            progress.advance(task)
        for p in precisions:  # the study's arrangement: side by side, one thread each
            progress.update(task, description=f"mvd + single side by side, {p}")
            procs = {m: _spawn(m, p, 1, updates, window_s, size=size) for m in ("mvd", "single")}
            for proc in procs.values():  # both warmed up before either is timed
                assert proc.stdout is not None
                json.loads(proc.stdout.readline())
            for proc in procs.values():
                assert proc.stdin is not None
                proc.stdin.write("go\n")
                proc.stdin.flush()
            pairs[p] = {m: _last(proc) for m, proc in procs.items()}
            progress.advance(task)
    from mvd.kernels import resolve_precision

    return {
        "command": " ".join(["benchmarks/bench_study_pace.py", *sys.argv[1:]]),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "cpu": cpu_model(),
        "bf16_convolutions": kernels._CPU_BF16,
        "bf16_units": kernels._CPU_BF16_FAST,
        "auto_precision": resolve_precision("auto", "cpu"),
        "size": size,
        "run_steps": steps,
        "alone": rows,
        "side_by_side": pairs,
    }


def section(size: int) -> str:
    return (
        SECTION if size == 84 else SECTION.replace("## Study pace", f"## Study pace at {size} px")
    )


def markdown(r: dict[str, Any]) -> str:
    size, run_steps = r.get("size", 84), r.get("run_steps", RUN_STEPS)
    lines = [
        section(size),
        "",
        f"`{r['command']}` ({r['date']}; {r['machine']}). CPU: {r['cpu']}; oneDNN bf16 "
        f"convolutions: {'yes' if r['bf16_convolutions'] else 'no'}, bf16 units (AMX or "
        f"AVX512-BF16): {'yes' if r['bf16_units'] else 'no'}; `agent.precision='auto'` takes "
        f"**{r['auto_precision']}** here.",
        "",
        f"Seconds per Panda Reach update ({size} px frames) at batch 128 (the study's), mean "
        "over whole odd/even cycles after two warm-up updates, each case alone in a fresh "
        "interpreter:",
        "",
        "| update | precision | threads | layout | s / update |",
        "|---|---|---|---|---|",
    ]
    label = {
        "mvd": "SAC-AE + decoder + MVD, 3 cameras",
        "single": "single camera SAC-AE",
        "vib": "VIB (SAC-AE + decoder), 3 cameras",
    }
    for x in r["alone"]:
        lines.append(
            f"| {label[x['method']]} | {x['precision']} | {x['threads']} | "
            f"{x['layout']} | {x['s_per_update']:.2f} |"
        )
    lines += [
        "",
        f"The study's arrangement (an MVD and a single-camera learner side by side, one thread "
        f"each, timed over the same window) and what it makes of one {run_steps:,}-step run "
        "(update time only: the paper-look rendering and the evaluations come on top):",
        "",
        "| precision | MVD s / update | single s / update | MVD run: update hours | single run: "
        "update hours |",
        "|---|---|---|---|---|",
    ]
    for p, pair in r["side_by_side"].items():
        m, s = pair["mvd"]["s_per_update"], pair["single"]["s_per_update"]
        lines.append(
            f"| {p} | {m:.2f} | {s:.2f} | {m * run_steps / 3600:.1f} | {s * run_steps / 3600:.1f} |"
        )
    for p, pair in r["side_by_side"].items():
        key = ("mvd", p, 2, "channels_last")
        alone = [
            x["s_per_update"]
            for x in r["alone"]
            if (x["method"], x["precision"], x["threads"], x["layout"]) == key
        ]
        if alone:
            side, both = pair["mvd"]["s_per_update"], alone[0]
            lines += [
                "",
                f"Reading ({p}): side by side an MVD update costs one core {side:.2f} s, "
                f"alone on both cores two cores {both:.2f} s: two runs side by side do "
                f"{2 * both / side:.2f}x the work of one run on two threads.",
            ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=4, help="timed updates per case (even)")
    ap.add_argument("--window", type=float, default=60.0, help="side-by-side window, seconds")
    ap.add_argument("--write-md", action="store_true")
    ap.add_argument("--render", action="store_true", help="only render the saved JSON")
    ap.add_argument("--size", type=int, default=84, help="frame size (px) of the study")
    ap.add_argument("--steps", type=int, default=RUN_STEPS, help="env steps of one run")
    ap.add_argument("--worker", nargs=7, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        m, p, t, lay, n, w, size = args.worker
        worker(m, p, int(t), lay, int(n), float(w), int(size))
        return
    results = RESULTS if args.size == 84 else RESULTS.with_name(f"study_pace_{args.size}px.json")
    r = measured_or_saved(
        results, args.render, lambda: measure(args.updates, args.window, args.size, args.steps)
    )
    publish(markdown(r), section(args.size), args.write_md, ROOT)


if __name__ == "__main__":
    main()
