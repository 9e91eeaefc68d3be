"""Env speed and memory: steps/s without rendering, with each camera and with all cameras; ms per
camera render; peak RSS of the env process. Every configuration runs in a fresh spawned process,
so that peak RSS is that env's alone and GL/driver settings (LP_NUM_THREADS) take effect.

    .venv/bin/python benchmarks/bench_envs.py                 # everything, about 7 minutes
    .venv/bin/python benchmarks/bench_envs.py --tasks smoke panda-reach --seconds 1

Results: benchmarks/results/envs.json (and a Markdown table on stdout for BENCHMARKS.md).
Variants beyond the two render modes are the cheap wins tried: TinyRenderer shadows on/off,
llvmpipe with one thread (``LP_NUM_THREADS=1``), and two envs side by side on the two cores.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "envs.json"


@dataclass(frozen=True)
class Case:
    """One configuration to measure."""

    task: str
    render: str = "fast"
    label: str = ""
    shadow: bool | None = None
    """Panda only: override TinyRenderer shadows (None: the render mode's default)."""
    env_vars: dict[str, str] = field(default_factory=dict)
    parallel: int = 1
    """Envs run side by side (one process each); >1 measures aggregate full-env steps/s only."""

    @property
    def name(self) -> str:
        return f"{self.task} [{self.render}{', ' + self.label if self.label else ''}]"


def default_cases(tasks: list[str]) -> list[Case]:
    cases: list[Case] = []
    for task in tasks:
        if task.startswith("panda"):
            cases += [
                Case(task, "fast"),
                Case(task, "fast", "shadows on", shadow=True),
                Case(task, "paper"),
                Case(task, "paper", "shadows off", shadow=False),
            ]
        elif task.startswith("metaworld"):
            cases += [Case(task, "fast"), Case(task, "paper")]
        else:
            cases.append(Case(task, "fast"))
    if "panda-reach" in tasks:
        cases.append(Case("panda-reach", "fast", "2 envs in parallel", parallel=2))
    if "metaworld-soccer" in tasks:
        one = {"LP_NUM_THREADS": "1"}
        cases += [
            Case("metaworld-soccer", "fast", "LP_NUM_THREADS=1", env_vars=one),
            Case("metaworld-soccer", "fast", "2 envs in parallel", parallel=2),
            Case("metaworld-soccer", "fast", "2 envs, LP_NUM_THREADS=1", env_vars=one, parallel=2),
        ]
    return cases


WINDOWS = 5
"""Each figure is taken over this many windows. The VM is shared (other sessions' jobs run on the
same two cores), so two numbers are kept: wall-clock steps/s of the best window (closest to an
uncontended run) and CPU ms per step of the best window (process CPU time, all threads: hardly
moved by other jobs; 1000 / CPU ms is what one free core would give a single-threaded env)."""


def _timed(fn: Any, seconds: float, min_iters: int) -> tuple[int, float, float]:
    """Call fn() until both `min_iters` calls and `seconds` have passed: (calls, wall s, CPU s)."""
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < min_iters or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n, time.perf_counter() - t0, time.process_time() - c0


def _best(fn: Any, seconds: float, min_iters: int) -> tuple[float, float]:
    """(best wall-clock calls/s, best CPU ms per call) over WINDOWS windows."""
    rates, cpu_ms = [], []
    for _ in range(WINDOWS):
        n, wall, cpu = _timed(fn, seconds / WINDOWS, max(1, min_iters // WINDOWS))
        rates.append(n / wall)
        cpu_ms.append(1000 * cpu / n)
    return round(max(rates), 1), round(min(cpu_ms), 2)


def measure(case: Case, seconds: float, full_env_only: bool = False) -> dict[str, Any]:
    """Runs in the child process."""
    os.environ.update(case.env_vars)
    import resource

    import numpy as np

    from mvd.envs import MultiViewEnv, make

    t0 = time.perf_counter()
    env = make(case.task, render=case.render, seed=0)  # type: ignore[arg-type]
    make_s = time.perf_counter() - t0
    sim: Any = env.sim
    if case.shadow is not None:
        sim.shadow = case.shadow
    rng = np.random.default_rng(0)
    spec = env.task
    out: dict[str, Any] = {"make_s": round(make_s, 3)}

    def env_step_fn(e: MultiViewEnv) -> Any:
        e.reset()

        def fn() -> None:
            _, _, _, truncated, _ = e.step(e.action_space.sample())
            if truncated:
                e.reset()

        return fn

    _timed(env_step_fn(env), min(1.0, seconds), 3)  # warm-up: first GL frames, caches, CPU clock
    out["all_cameras"] = _best(env_step_fn(env), seconds, 10)
    if not full_env_only:
        sim.reset(0)
        count = [0]

        def sim_step() -> None:
            sim.step(rng.uniform(-1, 1, spec.action_dim).astype(np.float32))
            count[0] += 1
            if count[0] % spec.episode_steps == 0:
                sim.reset(count[0])

        out["no_render"] = _best(sim_step, seconds, 50)
        out["per_camera"], out["render"] = {}, {}
        for cam in env.cameras:
            one = MultiViewEnv(
                sim,
                spec,
                cameras=(cam,),
                image_size=env.image_size,
                frame_stack=env.frame_stack,
                action_repeat=1,
                use_proprio=env.use_proprio,
                seed=0,
            )
            out["per_camera"][cam] = _best(env_step_fn(one), seconds, 10)
            per_s, cpu_ms = _best(lambda cam=cam: sim.render(cam), seconds, 10)
            out["render"][cam] = (round(1000 / per_s, 2), cpu_ms)  # (wall ms, CPU ms) per image
    env.close()
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def _child(case: Case, seconds: float, full_env_only: bool, queue: Any) -> None:
    try:
        queue.put(measure(case, seconds, full_env_only))
    except Exception as e:  # reported in the results, not fatal for the other cases
        queue.put({"error": f"{type(e).__name__}: {e}"})


def run_case(case: Case, seconds: float) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [
        ctx.Process(target=_child, args=(case, seconds, case.parallel > 1, queue))
        for _ in range(case.parallel)
    ]
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    if case.parallel == 1:
        return results[0]
    errors = [r["error"] for r in results if "error" in r]
    if errors:
        return {"error": errors[0]}
    return {
        "all_cameras": (
            round(sum(r["all_cameras"][0] for r in results), 1),
            round(statistics.mean(r["all_cameras"][1] for r in results), 2),
        ),
        "each": [r["all_cameras"] for r in results],
        "peak_rss_mb": max(r["peak_rss_mb"] for r in results),
    }


def machine() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import version

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        **{pkg: version(pkg) for pkg in ("pybullet", "panda-gym", "mujoco", "metaworld")},
        "mujoco_gl": os.environ.get("MUJOCO_GL", "egl (default)"),
    }


def markdown(rows: list[tuple[Case, dict[str, Any]]]) -> str:
    """steps/s are wall-clock (best window), parentheses hold CPU ms per step or per image."""

    def fmt(pair: Any) -> str:
        return f"{pair[0]:g} ({pair[1]:g})"

    lines = [
        "| task [render, variant] | no render: steps/s (CPU ms) | one camera: steps/s (CPU ms) "
        "| all cameras: steps/s (CPU ms) | ms per image: wall (CPU) | peak RSS MB |",
        "|---|---|---|---|---|---|",
    ]
    for case, r in rows:
        if "error" in r:
            lines.append(f"| {case.name} | error: {r['error']} | | | | |")
            continue
        no_render = fmt(r["no_render"]) if "no_render" in r else ""
        per_cam = "<br>".join(f"{c}: {fmt(v)}" for c, v in r.get("per_camera", {}).items())
        render = "<br>".join(f"{c}: {fmt(v)}" for c, v in r.get("render", {}).items())
        all_cams = fmt(r["all_cameras"])
        if "each" in r:
            all_cams = (
                f"{r['all_cameras'][0]:g} total ("
                + " + ".join(f"{v[0]:g}" for v in r["each"])
                + f"; {r['all_cameras'][1]:g} CPU ms each)"
            )
        lines.append(
            f"| {case.name} | {no_render} | {per_cam} | {all_cams} | {render} "
            f"| {r['peak_rss_mb']:g} |"
        )
    return "\n".join(lines)


def main() -> None:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mvd.envs.specs import TASKS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    cases = default_cases(args.tasks)
    rows: list[tuple[Case, dict[str, Any]]] = []
    console = Console()
    with Progress(
        TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console
    ) as progress:
        bar = progress.add_task("envs", total=len(cases))
        for case in cases:
            progress.update(bar, description=case.name)
            result = run_case(case, args.seconds)
            rows.append((case, result))
            progress.console.print(f"{case.name}: {result}")
            progress.advance(bar)
    report = {
        "date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "load_average_at_end": os.getloadavg(),
        "command": "python benchmarks/bench_envs.py",
        "machine": machine(),
        "image_size": 84,
        "units": "pairs are (wall-clock steps or images per s of the best window, CPU ms each)",
        "results": [{"case": asdict(c), "name": c.name, **r} for c, r in rows],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    console.print(f"wrote {args.out}")
    print(markdown(rows))


if __name__ == "__main__":
    main()
