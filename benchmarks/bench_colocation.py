"""The learner's speed where it really runs (issues 19 and 14): sharing the cores with its actor,
its evaluators and, in the study, a second run.

    .venv/bin/python benchmarks/bench_colocation.py                  # every setting, ~30 min idle
    .venv/bin/python benchmarks/bench_colocation.py --only up1-2t,up2-1t --seconds 120
    .venv/bin/python benchmarks/bench_colocation.py --render --write-md   # from the saved JSON

Every `up` setting runs the study's first run (studies/panda-reach-cpu.toml: Panda Reach, MVD,
3 cameras at 84 px in the paper's look, SAC-AE + decoder, batch 128, UTD 1, bf16, 1 actor,
evaluators on all cameras and on each camera) as `mvd-cluster up` would for the study, with
three changes so that a few minutes measure the steady state: 300 initial steps instead of
1,000 (updates start sooner), a 10k replay instead of 100k (memory; sampling cost does not
depend on it), and 1 evaluation episode (the evaluation at step 0 ends before the window; the
study evaluates 20 episodes every 2,500 env steps, about 5 % of its time, not measured here).
A setting starts one or two such clusters at once, waits for the first update plus a warm-up,
then reads updates and env steps from each run's progress.csv over `--seconds`, and stops
them (SIGINT, as the study does). "bare" settings time the update alone on random batches in a
fresh interpreter (no actor, no Zenoh): the speed a run could reach if nothing else ran.

Every process gets the launcher's malloc settings; OMP_WAIT_POLICY is the setting's (the
supervisor passes it on to every child). Results: benchmarks/results/colocation.json; a
Markdown table on stdout (`--write-md` puts it into BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine, write_section  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "colocation.json"
STUDY = ROOT / "studies" / "panda-reach-cpu.toml"
SECTION = "## The learner where it runs: co-location (benchmarks/bench_colocation.py, issue 19)"
TUNED = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
BENCH_SETS = [
    "learner.init_steps=300",
    "learner.replay_capacity=10000",
]
WARMUP_S = 30.0
START_TIMEOUT_S = 300.0
STOP_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Setting:
    name: str
    kind: str
    """'bare' (the update alone) or 'up' (clusters)."""
    runs: int
    """Clusters side by side (bare: 1)."""
    threads: int
    """Learner torch threads (agent.threads) of each run."""
    wait: str
    """OMP_WAIT_POLICY: 'PASSIVE' (the launcher's default until issue 19) or 'ACTIVE'."""
    what: str
    spin: int | None = None
    """GOMP_SPINCOUNT (libgomp, torch's OpenMP here): busy-wait iterations before a waiting
    thread sleeps; None: the policy's (PASSIVE 0, unset 300,000, ACTIVE 3e10)."""

    def env(self) -> dict[str, str]:
        spin = {} if self.spin is None else {"GOMP_SPINCOUNT": str(self.spin)}
        return {"OMP_WAIT_POLICY": self.wait, **spin}


SETTINGS = [
    Setting("bare-2t", "bare", 1, 2, "PASSIVE", "the update alone, 2 threads"),
    Setting("bare-2t-active", "bare", 1, 2, "ACTIVE", "the update alone, 2 threads, spinning"),
    Setting("bare-1t", "bare", 1, 1, "PASSIVE", "the update alone, 1 thread"),
    Setting("up1-2t", "up", 1, 2, "PASSIVE", "one run, learner on 2 threads (`up`'s default)"),
    Setting("up1-2t-active", "up", 1, 2, "ACTIVE", "one run, 2 threads, spinning"),
    Setting("up1-1t", "up", 1, 1, "PASSIVE", "one run, learner on 1 thread"),
    Setting("up2-1t", "up", 2, 1, "PASSIVE", "two runs side by side, 1 thread each (the study)"),
    Setting("up2-1t-active", "up", 2, 1, "ACTIVE", "two runs, 1 thread each, spinning"),
    Setting("up2-2t", "up", 2, 2, "PASSIVE", "two runs side by side, 2 threads each"),
    # libgomp's spin count between the two policies: a thread spins this long, then sleeps.
    Setting(
        "bare-2t-spin300k",
        "bare",
        1,
        2,
        "PASSIVE",
        "the update alone, 2 threads, spin 300k (OpenMP's default)",
        300_000,
    ),
    Setting(
        "bare-2t-spin30k", "bare", 1, 2, "PASSIVE", "the update alone, 2 threads, spin 30k", 30_000
    ),
    Setting("up1-2t-spin300k", "up", 1, 2, "PASSIVE", "one run, 2 threads, spin 300k", 300_000),
    Setting(
        "up2-2t-spin300k", "up", 2, 2, "PASSIVE", "two runs, 2 threads each, spin 300k", 300_000
    ),
    Setting("up1-2t-spin30k", "up", 1, 2, "PASSIVE", "one run, 2 threads, spin 30k", 30_000),
    Setting("up2-2t-spin30k", "up", 2, 2, "PASSIVE", "two runs, 2 threads each, spin 30k", 30_000),
]


# -- bare: the update alone ----------------------------------------------------------------------


def study_agent(threads: int, study_file: Path = STUDY) -> tuple[Any, Any]:
    """(agent, random batch) of an MVD run of `study_file` (default: the 84 px study), as its
    learner builds the agent."""
    import torch

    from mvd.agents import make_agent
    from mvd.config import merge_dicts, preset
    from mvd.envs import obs_spec_of
    from mvd.types import random_batch

    study = tomllib.loads(study_file.read_text())
    over = merge_dicts(study["config"], {"agent": {"threads": threads, "method": "mvd"}})
    cfg = preset(study["preset"], **over)
    torch.set_num_threads(threads)  # as the learner process does (runtime.process.torch_threads)
    spec = obs_spec_of(cfg.env)
    return make_agent(cfg.agent, spec, seed=0), random_batch(spec, cfg.agent.batch_size, 0)


def bare_worker(threads: int, seconds: float) -> None:
    """Print one JSON line: updates/s of the study's update (the study's config, as the
    learner builds its agent) on random batches for `seconds`."""
    agent, batch = study_agent(threads)
    for _ in range(2):  # warm-up cycle
        agent.update(batch)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n % 2:  # whole odd/even cycles
        agent.update(batch)
        n += 1
    wall = time.perf_counter() - t0
    print(json.dumps({"updates": n, "wall_s": wall}), flush=True)


def run_bare(s: Setting, seconds: float) -> dict[str, Any]:
    env = {**os.environ, **TUNED, **s.env(), "OMP_NUM_THREADS": str(s.threads)}
    cmd = [sys.executable, __file__, "--bare-worker", str(s.threads), "--seconds", str(seconds)]
    out = subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True, text=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    ups = r["updates"] / r["wall_s"]
    return {"updates_per_s": [ups], "total_updates_per_s": ups, "env_steps_per_s": [None]}


# -- up: clusters --------------------------------------------------------------------------------


def _flatten(prefix: str, value: Any) -> list[str]:
    if isinstance(value, dict):
        return [x for k, v in value.items() for x in _flatten(f"{prefix}{k}.", v)]
    return [f"{prefix[:-1]}={value}"]


def study_command(runs_dir: Path, run_id: str, threads: int, seed: int) -> list[str]:
    """The study's first run (MVD) as `up` runs it for the study (experiments/study.py's `up_args`,
    read from the TOML here: benchmarks import nothing from deploy), with this benchmark's
    changes (module doc)."""
    study = tomllib.loads(STUDY.read_text())
    if study["methods"][0] != "mvd":
        raise SystemExit(f"{STUDY}: expected mvd as the first method, got {study['methods'][0]}")
    ev = study["eval"]
    args = [
        "--preset",
        study["preset"],
        "--run",
        run_id,
        "--seed",
        str(seed),
        "--steps",
        "1000000",
        "--runs-dir",
        str(runs_dir),
        "--method",
        "mvd",
        "--actors",
        str(study["actors"]),
        "--eval-every",
        str(ev["every"]),
        "--eval-episodes",
        "1",
        "--evaluators",
        ",".join(ev["camera_sets"]),
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--no-live",
    ]
    sets = [*_flatten("", study["config"]), *BENCH_SETS, f"agent.threads={threads}"]
    extra = [x for item in sets for x in ("--set", item)]
    return [sys.executable, "-m", "deploy.cli", "up", *args, *extra]


def _rows(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    with path.open() as fh:
        out = []
        for r in csv.DictReader(fh):
            try:
                out.append({k: float(r[k]) for k in ("time", "env_steps", "updates")})
            except (KeyError, TypeError, ValueError):
                continue
        return out


def _first_update_time(path: Path) -> float | None:
    return next((r["time"] for r in _rows(path) if r["updates"] > 0), None)


def _rate(path: Path, t0: float, t1: float) -> tuple[float, float]:
    """(updates/s, env steps/s) between the rows nearest to t0 and t1 (wall clock)."""
    every = _rows(path)
    rows = [r for r in every if t0 <= r["time"] <= t1]
    if len(rows) < 2:
        times = [round(r["time"] - t0, 1) for r in every[-20:]]
        raise RuntimeError(
            f"{path}: fewer than 2 progress rows in the window of {t1 - t0:.0f} s "
            f"(the last rows at {times} s from its start)"
        )
    a, b = rows[0], rows[-1]
    dt_s = b["time"] - a["time"]
    return (b["updates"] - a["updates"]) / dt_s, (b["env_steps"] - a["env_steps"]) / dt_s


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for p in procs:
        try:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def run_up(s: Setting, seconds: float, log_dir: Path) -> dict[str, Any]:
    env = {**os.environ, **TUNED, **s.env(), "PYTHONUNBUFFERED": "1"}
    with tempfile.TemporaryDirectory(prefix="bench-colocation-") as tmp:
        runs_dir = Path(tmp)
        procs, paths = [], []
        try:
            for i in range(s.runs):
                run_id = f"{s.name}-{i}"
                cmd = study_command(runs_dir, run_id, s.threads, seed=i)
                log = (log_dir / f"{run_id}.log").open("wb")
                procs.append(
                    subprocess.Popen(
                        cmd,
                        env=env,
                        cwd=ROOT,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        start_new_session=True,
                    )
                )
                log.close()
                paths.append(runs_dir / run_id / "progress.csv")
            deadline = time.monotonic() + START_TIMEOUT_S
            firsts: list[float | None] = [None] * s.runs
            while None in firsts:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{s.name}: no update within {START_TIMEOUT_S:.0f} s")
                if any(p.poll() is not None for p in procs):
                    raise RuntimeError(f"{s.name}: a cluster exited early (logs in {log_dir})")
                firsts = [_first_update_time(p) for p in paths]
                time.sleep(2.0)
            t0 = max(f for f in firsts if f is not None) + WARMUP_S
            time.sleep(max(0.0, t0 - time.time()) + seconds)
            t1 = time.time()
            rates = [_rate(p, t0, t1) for p in paths]
            load = os.getloadavg()[0]
        finally:
            _stop(procs)
    ups = [r[0] for r in rates]
    return {
        "updates_per_s": ups,
        "total_updates_per_s": sum(ups),
        "env_steps_per_s": [r[1] for r in rates],
        "load_1min": load,
    }


# -- report --------------------------------------------------------------------------------------


def _markdown(results: dict[str, Any]) -> str:
    by = {r["name"]: r for r in results["settings"]}
    # The bare idle speed: the fastest bare 2-thread setting measured (whatever its OpenMP).
    bare = max(
        (
            r["total_updates_per_s"]
            for r in results["settings"]
            if r["kind"] == "bare" and r["threads"] == 2
        ),
        default=None,
    )
    one = by.get("up1-2t", {}).get("total_updates_per_s")
    lines = [
        SECTION,
        "",
        f"Command: `{results['command']}`. Machine: {results['machine']}. Date: {results['date']}.",
        "Panda Reach as the study runs it (MVD, 3 cameras, 84 px paper look, SAC-AE + decoder,",
        "batch 128, UTD 1, bf16, 1 actor, evaluators all + each; 300 initial steps, 10k replay,",
        f"no evaluation in the window), {results['seconds']:.0f} s per setting after the first",
        f"update + {WARMUP_S:.0f} s. One run of each setting, in the order of the table.",
        "",
        "| setting | what | OpenMP | updates/s per run | together | vs the fastest bare 2 "
        "threads | vs one run (`up1-2t`) | env steps/s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results["settings"]:
        per = " + ".join(f"{u:.3f}" for u in r["updates_per_s"])
        tot = r["total_updates_per_s"]
        steps = " + ".join("-" if v is None else f"{v:.3f}" for v in r["env_steps_per_s"])
        vb = f"{tot / bare:.2f}" if bare else "-"
        vo = f"{tot / one:.2f}" if one and r["kind"] == "up" else "-"
        omp = r["wait"] if r.get("spin") is None else f"spin {r['spin']:,}"
        lines.append(
            f"| `{r['name']}` | {r['what']} | {omp} | {per} | {tot:.3f} | {vb} | {vo} | {steps} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=150.0, help="measured window per setting")
    ap.add_argument("--bare-seconds", type=float, default=60.0, help="timed updates, bare")
    ap.add_argument("--only", default="", help="comma-separated setting names")
    ap.add_argument("--write-md", action="store_true", help="rewrite BENCHMARKS.md's section")
    ap.add_argument("--render", action="store_true", help="only render the saved JSON")
    ap.add_argument("--bare-worker", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bare_worker:
        bare_worker(args.bare_worker, args.seconds)
        return
    if args.render:
        results = json.loads(RESULTS.read_text())
    else:
        names = [n for n in args.only.split(",") if n]
        known = {s.name for s in SETTINGS}
        bad = [n for n in names if n not in known]
        if bad:
            raise SystemExit(f"--only: unknown {bad}; allowed: {', '.join(sorted(known))}")
        chosen = [s for s in SETTINGS if not names or s.name in names]
        results = measure(chosen, args)
    md = _markdown(results)
    print(md)
    if args.write_md:
        write_section(ROOT / "BENCHMARKS.md", SECTION, md)


def measure(chosen: list[Setting], args: argparse.Namespace) -> dict[str, Any]:
    """Run `chosen`; with --only, the results replace those of the same settings in the saved
    JSON (the others are kept, so that a table can be completed setting by setting)."""
    from rich.progress import Progress, TimeElapsedColumn

    log_dir = Path(tempfile.mkdtemp(prefix="bench-colocation-logs-"))
    kept: list[dict[str, Any]] = []
    if args.only and RESULTS.exists():
        kept = json.loads(RESULTS.read_text())["settings"]
    order = [s.name for s in SETTINGS]
    results: dict[str, Any] = {"seconds": args.seconds, "settings": kept}

    def save(r: dict[str, Any]) -> None:
        kept[:] = [x for x in kept if x["name"] != r["name"]] + [r]
        kept.sort(key=lambda x: order.index(x["name"]) if x["name"] in order else len(order))
        now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        results.update(
            command="benchmarks/bench_colocation.py " + " ".join(sys.argv[1:]),
            date=now,
            machine=machine(),
        )
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")  # partial results survive

    with Progress(*Progress.get_default_columns(), TimeElapsedColumn()) as progress:
        task = progress.add_task("settings", total=len(chosen))
        for s in chosen:
            progress.update(task, description=f"{s.name}: {s.what}")
            if s.kind == "bare":
                r = run_bare(s, args.bare_seconds)
            else:
                r = run_up(s, args.seconds, log_dir)
            when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
            secs = args.bare_seconds if s.kind == "bare" else args.seconds
            save({**asdict(s), **r, "date": when, "seconds": secs})
            progress.console.print(s.name, json.dumps(r), markup=False)
            progress.advance(task)
    return results


if __name__ == "__main__":
    main()
