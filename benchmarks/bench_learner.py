"""Learner update speed: the fused `mvd.agents` update against a naive one, FLOP/s, malloc.

    .venv/bin/python benchmarks/bench_learner.py            # everything, about 10 minutes idle
    .venv/bin/python benchmarks/bench_learner.py --quick    # fewer cases, one cycle each
    .venv/bin/python benchmarks/bench_learner.py --write-md # also rewrite BENCHMARKS.md's section
    .venv/bin/python benchmarks/bench_learner.py --render --write-md  # from the saved JSON

Cases (batch 128, random uint8 pixels, 84x84):
- Panda: SAC-AE + decoder + MVD, 3 cameras, frame stack 1;
- MetaWorld: DrQ (K = M = 2) + MVD, 2 cameras, frame stack 3, proprio 4;
- each fused (`Agent.update`: every camera encoded once per update) in fp32 and bf16, 1 and 2
  threads; and naive (fp32, NCHW): `mvd.agents.reference_update`, the same update written as
  the official code runs it, every loss re-encoding the batch, one plain Adam per loss (tested
  equal to `Agent.update`: tests/test_update_fidelity.py);
- the reference-variant config (MVD every 2 updates, EMA keys), the closest to the official code
  whose Panda update takes 12.8 s here (the official code as shipped, measured on this machine).
Times are per update over whole odd/even cycles (actor, target and MVD steps run every 2nd
update), after one warm-up cycle; all cases live at once and run interleaved, one cycle each
per round, and each reports its best round (the machine is shared) and its median. FLOPs of an
update are counted with torch's FlopCounterMode (convs and matmuls, forward and backward; on
the unfused path, the same math) and set against a measured conv peak.

Workers run in fresh interpreters: one with MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=1e11 (what
the launcher sets: large activations are otherwise mmapped and page-faulted on every op) for
all cases, one with glibc's defaults for the headline pair.
Results: benchmarks/results/learner.json; a Markdown table on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "learner.json"
TUNED = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
OFFICIAL_PANDA_S = 12.8
"""The official code's Panda MVD update on this CPU, as shipped, glibc defaults (measured)."""
OFFICIAL_PANDA_TUNED_S = 7.8
SECTION = "## Learner update (mvd/agents)"


@dataclass(frozen=True)
class Case:
    task: str
    """'panda' or 'metaworld'."""
    mode: str
    """'fused' or 'naive'."""
    precision: str
    threads: int
    variant: str = "paper"

    @property
    def name(self) -> str:
        v = "" if self.variant == "paper" else ", reference MVD"
        return f"{self.task} {self.mode} {self.precision} {self.threads}t{v}"


# -- worker side (imports torch) ------------------------------------------------------------------


def _setup(case: Case) -> tuple[Any, Any, Any]:
    import torch

    from mvd.agents import make_agent
    from mvd.config import AgentConfig, MVDConfig
    from mvd.types import ObsSpec, random_batch

    if case.task == "panda":
        cams = ("first_person", "third_person_front", "third_person_side")
        spec, base = ObsSpec(cams, (3, 84, 84), 3, 0), "sac_ae"
    else:
        spec, base = ObsSpec(("first_person", "third_person"), (9, 84, 84), 4, 4), "drq"
    mvd = MVDConfig() if case.variant == "paper" else MVDConfig(variant="reference", update_every=2)
    cfg = AgentConfig(
        base=base,  # type: ignore[arg-type]
        method="mvd",
        mvd=mvd,
        precision=case.precision,  # type: ignore[arg-type]
        threads=case.threads,
        # The naive update mirrors the official code: NCHW fp32.
        channels_last=case.mode == "fused",
    )
    torch.set_num_threads(case.threads or os.cpu_count() or 1)  # as the learner process does
    agent = make_agent(cfg, spec, seed=0)
    batch = random_batch(spec, 128, 0)
    if case.mode == "naive":
        from mvd.agents.reference_update import reference_optimizers, reference_update

        opts = reference_optimizers(agent)
        return agent, batch, lambda a, b: reference_update(a, b, opts)
    return agent, batch, type(agent).update


def conv_peak(precision: str, threads: int, seconds: float) -> dict[str, float]:
    """FLOP/s of a big 3x3 conv (forward, channels_last), and of the encoder's own layer."""
    import torch

    torch.set_num_threads(threads)
    out: dict[str, float] = {}
    shapes = {"big_conv": (64, 64, 64, 64), "encoder_layer": (384, 32, 41, 41)}
    for name, (n, c, h, w) in shapes.items():
        conv = torch.nn.Conv2d(c, c, 3).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        x = torch.rand(n, c, h, w).contiguous(memory_format=torch.channels_last)
        flops = 2 * n * c * c * 9 * (h - 2) * (w - 2)
        cast = (
            torch.autocast("cpu", dtype=torch.bfloat16)
            if precision == "bfloat16"
            else nullcontext()
        )
        with torch.no_grad(), cast:
            conv(x)
            # Best of short windows: the machine is shared, a window without neighbours is the
            # closest to the kernel's own speed.
            best, t_end = float("inf"), time.perf_counter() + seconds
            while time.perf_counter() < t_end:
                t0 = time.perf_counter()
                conv(x)
                conv(x)
                best = min(best, (time.perf_counter() - t0) / 2)
        out[name] = flops / best
    return out


def flops_by_op(update: Any, agent: Any, batch: Any) -> dict[str, float]:
    """FLOPs of one update by aten op ('convolution', 'convolution_backward', 'mm', ...), mean
    over one odd/even cycle."""
    from torch.utils.flop_counter import FlopCounterMode

    import mvd.kernels

    # FlopCounterMode has no formula for oneDNN's fused conv+ReLU op: count the same math on
    # the unfused path.
    fused, mvd.kernels._ONEDNN_FUSION = mvd.kernels._ONEDNN_FUSION, False
    try:
        with FlopCounterMode(display=False) as counter:
            update(agent, batch)
            update(agent, batch)
    finally:
        mvd.kernels._ONEDNN_FUSION = fused
    return {
        str(op).removeprefix("aten."): n / 2
        for op, n in counter.get_flop_counts()["Global"].items()
    }


def count_flops(update: Any, agent: Any, batch: Any) -> float:
    """FLOPs of one update (mean over one odd/even cycle)."""
    return sum(flops_by_op(update, agent, batch).values())


def run_group(cases: list[Case], rounds: int, flops: bool, emit: Any) -> None:
    """Time `cases` interleaved: `rounds` rounds of one odd/even cycle of each case in turn.

    The machine is shared, so a case is reported by its best cycle (the least disturbed) and
    its median; interleaving puts every case under the same background load.
    """
    import gc

    import torch

    live: list[Any] = []
    for case in cases:
        torch.set_num_threads(case.threads)
        agent, batch, update = _setup(case)
        t0 = time.perf_counter()
        update(agent, batch)
        first = time.perf_counter() - t0
        update(agent, batch)  # the rest of the warm-up cycle
        live.append((case, agent, batch, update, first, [], []))
    loads = []
    for _ in range(rounds):
        loads.append(os.getloadavg()[0])
        for case, agent, batch, update, _, walls, cpus in live:
            torch.set_num_threads(case.threads)
            w0, c0 = time.perf_counter(), time.process_time()
            update(agent, batch)
            update(agent, batch)
            walls.append((time.perf_counter() - w0) / 2)
            cpus.append((time.process_time() - c0) / 2)
    counted: set[tuple[str, str, str]] = set()
    for case, agent, batch, update, first, walls, cpus in live:
        walls_sorted = sorted(walls)
        result: dict[str, Any] = {
            **asdict(case),
            "name": case.name,
            "s_per_update": walls_sorted[0],
            "median_s": walls_sorted[len(walls) // 2],
            "cycles_s": walls,
            "cpu_s_per_update": min(cpus),
            "first_update_s": first,
            "load_per_round": loads,
        }
        key = (case.task, case.mode, case.variant)
        if flops and key not in counted:
            counted.add(key)
            torch.set_num_threads(case.threads)
            result["flops_per_update"] = count_flops(update, agent, batch)
        emit(result)
    del live
    gc.collect()


def worker(cases: list[Case], rounds: int, peak_s: float, flops: bool) -> None:
    """Run `cases` in this interpreter, all interleaved; one JSON line per result on stdout."""
    sys.path.insert(0, str(ROOT))

    def emit(res: dict[str, Any]) -> None:
        print(json.dumps({"case": res}), flush=True)

    if peak_s > 0:
        for precision in sorted({c.precision for c in cases}):
            for threads in sorted({c.threads for c in cases}):
                peaks = conv_peak(precision, threads, peak_s)
                print(json.dumps({"peak": {"precision": precision, "threads": threads, **peaks}}))
                sys.stdout.flush()
    run_group(cases, rounds, flops, emit)


# -- orchestrator ---------------------------------------------------------------------------------


def plan(quick: bool, bf16: bool = True) -> tuple[list[Case], list[Case]]:
    """(cases under the tuned malloc, cases under glibc defaults); without `bf16` (a CPU whose
    oneDNN has no bf16 convolution: `mvd.kernels._CPU_BF16`) its cases run in fp32 instead."""
    tuned, defaults = _plan(quick)
    if bf16:
        return tuned, defaults

    def fp32(cases: list[Case]) -> list[Case]:
        return list(dict.fromkeys(dataclasses.replace(c, precision="float32") for c in cases))

    return fp32(tuned), fp32(defaults)


def _plan(quick: bool) -> tuple[list[Case], list[Case]]:
    if quick:
        tuned = [
            Case("panda", "fused", "bfloat16", 2),
            Case("panda", "fused", "float32", 2),
            Case("panda", "naive", "float32", 2),
            Case("metaworld", "fused", "bfloat16", 2),
            Case("metaworld", "naive", "float32", 2),
        ]
        return tuned, [Case("panda", "fused", "bfloat16", 2)]
    tuned = []
    for task in ("panda", "metaworld"):
        tuned += [
            Case(task, "fused", "bfloat16", 2),
            Case(task, "fused", "bfloat16", 1),
            Case(task, "fused", "float32", 2),
            Case(task, "fused", "float32", 1),
            Case(task, "naive", "float32", 2),
        ]
    tuned += [
        Case("panda", "fused", "bfloat16", 2, "reference"),
        Case("panda", "naive", "float32", 2, "reference"),
    ]
    defaults = [
        Case("panda", "fused", "bfloat16", 2, "reference"),
        Case("panda", "naive", "float32", 2, "reference"),
    ]
    return tuned, defaults


def _run_worker(
    cases: list[Case], env: dict[str, str], args: argparse.Namespace, progress: Any, task: Any
) -> Iterator[dict[str, Any]]:
    child_env = {k: v for k, v in os.environ.items() if k not in TUNED} | env
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        json.dumps([asdict(c) for c in cases]),
        "--rounds",
        str(args.rounds),
        "--peak-seconds",
        str(args.peak_seconds),
    ]
    if args.no_flops:
        cmd.append("--no-flops")
    with subprocess.Popen(cmd, env=child_env, stdout=subprocess.PIPE, text=True, cwd=ROOT) as p:
        assert p.stdout is not None
        for line in p.stdout:
            msg = json.loads(line)
            if "case" in msg:
                progress.update(task, advance=1, description=msg["case"]["name"])
            yield msg
        if p.wait() != 0:
            raise SystemExit(f"worker failed with exit code {p.returncode}")


def _fmt_table(results: dict[str, Any]) -> str:
    rows = results["tuned"]
    peaks = {(p["precision"], p["threads"]): p for p in results["peaks"]}
    naive = {
        (r["task"], r["threads"], r["variant"]): r["s_per_update"]
        for r in rows
        if r["mode"] == "naive"
    }
    flops = {
        (r["task"], r["mode"], r["variant"]): r["flops_per_update"]
        for r in rows
        if "flops_per_update" in r
    }
    out = [
        "| case | s/update (median) | updates/s | x naive fp32 | GFLOP/update | "
        "achieved GFLOP/s | % of big-conv peak |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["s_per_update"]
        nv = naive.get((r["task"], 2, r["variant"]))
        nv_same = naive.get((r["task"], r["threads"], r["variant"]))
        ratio = "-" if r["mode"] == "naive" else f"{(nv_same or nv) / s:.1f}x" if nv else "-"
        if r["mode"] != "naive" and nv_same is None and nv is not None:
            ratio += " (vs 2t)"
        f = flops.get((r["task"], r["mode"], r["variant"]))
        peak = peaks.get((r["precision"], r["threads"]), {}).get("big_conv")
        gf = "-" if f is None else f"{f / 1e9:.0f}"
        ach = "-" if f is None else f"{f / s / 1e9:.0f}"
        pct = "-" if f is None or not peak else f"{100 * f / s / peak:.0f} %"
        med = r.get("median_s", s)
        out.append(
            f"| {r['name']} | {s:.2f} ({med:.2f}) | {1 / s:.2f} | {ratio} | {gf} | {ach} | {pct} |"
        )
    return "\n".join(out)


def _markdown(results: dict[str, Any]) -> str:
    peaks = results["peaks"]
    peak_rows = [
        "| precision | threads | big conv 64->64 3x3 (64x64x64) | "
        "encoder layer 32->32 (384x41x41) |",
        "|---|---|---|---|",
    ]
    for p in peaks:
        peak_rows.append(
            f"| {p['precision']} | {p['threads']} | {p['big_conv'] / 1e9:.0f} GFLOP/s | "
            f"{p['encoder_layer'] / 1e9:.0f} GFLOP/s |"
        )
    dflt = results["defaults"]
    tuned_by_name = {r["name"]: r for r in results["tuned"]}
    pair = {r["name"]: r for r in results.get("malloc", {}).get("tuned", [])} or tuned_by_name
    d_rows = ["| case | glibc defaults s/update | tuned malloc s/update |", "|---|---|---|"]
    for r in dflt:
        t = pair.get(r["name"])
        d_rows.append(
            f"| {r['name']} | {r['s_per_update']:.2f} | {t['s_per_update']:.2f} |"
            if t
            else f"| {r['name']} | {r['s_per_update']:.2f} | - |"
        )
    name = "panda fused bfloat16 2t, reference MVD"
    ref = tuned_by_name.get(name)
    ref_dflt = next((r for r in dflt if r["name"] == name), None)
    if ref and name in pair:
        ref = min(ref, pair[name], key=lambda r: r["s_per_update"])
    ref_line = ""
    if ref:
        t, d = ref["s_per_update"], None if ref_dflt is None else ref_dflt["s_per_update"]
        ref_line = (
            "Against the official code's Panda MVD update on this CPU (measured as shipped: "
            f"{OFFICIAL_PANDA_S} s with glibc defaults, {OFFICIAL_PANDA_TUNED_S} s tuned), the "
            "fused update of the closest config (reference MVD, bf16, 2 threads) takes "
            f"{t:.2f} s tuned ({OFFICIAL_PANDA_TUNED_S / t:.1f}x less than {OFFICIAL_PANDA_TUNED_S}"
            f" s; {OFFICIAL_PANDA_S / t:.1f}x less than the as-shipped {OFFICIAL_PANDA_S} s)"
            + (
                ""
                if d is None
                else f" and {d:.2f} s with glibc defaults ({OFFICIAL_PANDA_S / d:.1f}x less than "
                f"{OFFICIAL_PANDA_S} s)"
            )
            + "; the project aims at 6x.\n"
        )
    m = results["meta"]
    return (
        f"{SECTION}\n\n"
        f"Command: `{m['command']}`. Machine: {m['machine']}. Date: {m['date']}. "
        f"torch {m['torch']}. Load average at the start / end: {m['load_start']} / "
        f"{m['load_end']} (the machine is shared: timings move by tens of percent).\n"
        "Batch 128, 84x84, MVD paper variant unless marked; Panda = SAC-AE + decoder, 3 cameras; "
        "MetaWorld = DrQ (K = M = 2), 2 cameras, frame stack 3, proprio 4. Fused = `Agent.update` "
        "(each camera encoded once per update, bf16 autocast on convs, channels_last); naive = "
        "`mvd.agents.reference_update` (each loss re-encodes, fp32, NCHW, as the official code). "
        "Best (and median) of the rounds; each round times one odd/even cycle of every case in "
        "turn (all cases interleaved), after a warm-up cycle; MALLOC_MMAP_MAX_=0 "
        "MALLOC_TRIM_THRESHOLD_=1e11 (the launcher's setting).\n\n"
        f"{_fmt_table(results)}\n\n"
        "FLOPs: torch FlopCounterMode over an odd/even cycle (convs + matmuls, forward and "
        "backward); the same count holds for bf16. Conv peak (forward, channels_last):\n\n"
        + "\n".join(peak_rows)
        + "\n\nglibc malloc defaults vs the tuned malloc (fresh interpreters run alternately, "
        "best of their rounds):\n\n" + "\n".join(d_rows) + "\n\n" + ref_line
    )


def write_section(md: str, path: Path) -> None:
    """Replace (or append) this benchmark's section of BENCHMARKS.md, leaving the rest alone."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    start = text.find(SECTION)
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + md
    else:
        nxt = text.find("\n## ", start + len(SECTION))
        text = text[:start] + md + ("" if nxt < 0 else text[nxt + 1 :])
    path.write_text(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer cases, one timed cycle")
    ap.add_argument("--rounds", type=int, default=None, help="timed cycles per case (best kept)")
    ap.add_argument("--peak-seconds", type=float, default=2.0, help="seconds per conv-peak shape")
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP counts")
    ap.add_argument("--write-md", action="store_true", help="rewrite BENCHMARKS.md's section")
    ap.add_argument("--render", action="store_true", help="only re-render the saved results")
    ap.add_argument(
        "--defaults-only",
        action="store_true",
        help="rerun only the glibc-defaults cases into the saved results (after a noisy run)",
    )
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.render:
        md = _markdown(json.loads(RESULTS.read_text()))
        print(md)
        if args.write_md:
            write_section(md, ROOT / "BENCHMARKS.md")
        return
    if args.rounds is None:
        args.rounds = 1 if args.quick else 2
    if args.worker:
        cases = [Case(**c) for c in json.loads(args.worker)]
        worker(cases, args.rounds, args.peak_seconds, not args.no_flops)
        return

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mvd.kernels import _CPU_BF16

    tuned, defaults = plan(args.quick, bf16=_CPU_BF16)
    results: dict[str, Any] = {"tuned": [], "defaults": [], "peaks": []}
    if args.defaults_only:
        results = json.loads(RESULTS.read_text())
        results["defaults"] = []
        tuned = []
    load_start = " ".join(f"{x:.1f}" for x in os.getloadavg())
    t0 = time.perf_counter()
    with Progress(
        TextColumn("{task.description:<44}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
    ) as progress:
        n_malloc = 2 * len(defaults) * (2 if args.defaults_only else 1)
        task = progress.add_task("starting", total=len(tuned) + n_malloc)
        for msg in _run_worker(tuned, TUNED, args, progress, task) if tuned else []:
            if "peak" in msg:
                results["peaks"].append(msg["peak"])
            else:
                results["tuned"].append(msg["case"])
        # glibc defaults against the tuned malloc on the same cases, in alternating fresh
        # interpreters (so that both see the same background load); best of each.
        no_extra = replace_args(args, peak_seconds=0.0, no_flops=True, rounds=2)
        runs: dict[str, dict[str, dict[str, Any]]] = {"defaults": {}, "tuned": {}}
        for _ in range(2 if args.defaults_only else 1):
            for kind, env in (("defaults", {}), ("tuned", TUNED)):
                for msg in _run_worker(defaults, env, no_extra, progress, task):
                    r = msg["case"]
                    best = runs[kind].get(r["name"])
                    if best is None or r["s_per_update"] < best["s_per_update"]:
                        runs[kind][r["name"]] = r
        results["malloc"] = {k: list(v.values()) for k, v in runs.items()}
        results["defaults"] = results["malloc"]["defaults"]
    import torch

    if args.defaults_only:
        results["meta"]["defaults_rerun"] = dt.datetime.now().isoformat(timespec="minutes")
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")
        print(_markdown(results))
        return
    results["meta"] = {
        "command": "benchmarks/bench_learner.py" + (" --quick" if args.quick else ""),
        "machine": f"{os.cpu_count()}-core {platform.processor() or 'x86_64'} Xeon with AMX-BF16, "
        "no GPU",
        "date": dt.date.today().isoformat(),
        "torch": torch.__version__,
        "load_start": load_start,
        "load_end": " ".join(f"{x:.1f}" for x in os.getloadavg()),
        "wall_s": time.perf_counter() - t0,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    md = _markdown(results)
    print(md)
    if args.write_md:
        write_section(md, ROOT / "BENCHMARKS.md")
    print(f"results: {RESULTS} ({results['meta']['wall_s']:.0f} s)")


def replace_args(args: argparse.Namespace, **kw: Any) -> argparse.Namespace:
    new = argparse.Namespace(**vars(args))
    for k, v in kw.items():
        setattr(new, k, v)
    return new


if __name__ == "__main__":
    main()
