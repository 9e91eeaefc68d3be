"""Where the learner update's time goes (issue 19): a torch.profiler breakdown of the fused
Panda update (SAC-AE + decoder + MVD, 3 cameras, 84x84, batch 128: the study's first run's
agent, built from studies/panda-reach-cpu.toml as its learner builds it).

    .venv/bin/python benchmarks/profile_update.py [--threads 2] [--cycles 3] [--write-md]

Two views of the same profiled odd/even cycles (after one warm-up cycle):
- by phase: wall time inside the update's parts (encoding o_t / o_{t+1}, the critic target,
  the losses and decoder forward, each backward pass, the optimiser steps, actor + α, targets),
  marked with `record_function` around the Agent's methods from this script (the library
  carries no profiling hooks);
- by op kind: self CPU time of the aten ops, grouped (conv forward, conv backward, matmuls,
  optimiser kernels, casts and copies, the rest), with the top ops of each group.
The batch the learner samples before each update is outside `update` (BENCHMARKS.md, Replay).
Results: benchmarks/results/profile_update_<threads>t.json; Markdown on stdout (`--write-md`:
BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import os
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, measured_or_saved, publish  # noqa: E402

RESULTS_DIR = ROOT / "benchmarks" / "results"
SECTION = "## Where the update's time goes (benchmarks/profile_update.py, issue 19)"

KINDS = [
    ("conv backward", ("convolution_backward", "mkldnn_convolution_backward")),
    (
        "conv forward",
        ("convolution", "mkldnn_convolution", "_convolution", "conv2d", "_convolution_pointwise"),
    ),
    ("matmul (MLP heads, InfoNCE)", ("addmm", "mm", "bmm", "linear", "matmul", "baddbmm")),
    ("optimiser (fused Adam, Polyak)", ("_fused_adam", "_foreach", "lerp")),
    (
        "casts and copies",
        (
            "copy_",
            "_to_copy",
            "to",
            "clone",
            "contiguous",
            "cat",
            "stack",
            "empty_like",
            "fill_",
            "zero_",
            "zeros",
            "index",
            "select_backward",
            "slice_backward",
            "pad",
            "constant_pad_nd",
            "as_strided",
        ),
    ),
]


def kind_of(name: str) -> str:
    op = name.split("::", 1)[1]
    for kind, names in KINDS:
        if any(op == n or op.startswith(n + "_") or op == n + "_" for n in names):
            return kind
    return "other (elementwise, norms, reductions)"


def _mark(obj: Any, attr: str, label: str) -> None:
    import torch

    fn = getattr(obj, attr)

    @functools.wraps(fn)
    def marked(*a: Any, **kw: Any) -> Any:
        with torch.profiler.record_function(label):
            return fn(*a, **kw)

    setattr(obj, attr, marked)


PHASES = [
    "encode (all conv passes, forward)",
    "forward (encoding + every loss + decoder)",
    "(of which losses + decoder forward)",
    "backward: L_rec (encoders + decoder)",
    "backward: L_Q + L_MVD",
    "optimiser steps",
    "actor + alpha (forward, backward, steps)",
    "targets (Polyak)",
]


def instrument(agent: Any) -> None:
    """Mark the update's phases (module doc) on this agent, and torch's two backward entry
    points process-wide (this script runs nothing else)."""
    import torch

    _mark(agent, "_encode", PHASES[0])
    _mark(agent, "_actor_and_alpha_step", PHASES[6])
    _mark(agent, "_update_targets", PHASES[7])
    for part in ("_inputs", "_critic_loss", "_aux_loss", "_recon_loss", "_actor_inputs"):
        _mark(agent, part, PHASES[2])  # the forward (PHASES[1]) is these and the encoding
    for opt in agent.state.optimizers.values():
        _mark(opt, "step", PHASES[5])
    grad = torch.autograd.grad

    def marked_grad(*a: Any, **kw: Any) -> Any:
        with torch.profiler.record_function(PHASES[3]):
            return grad(*a, **kw)

    torch.autograd.grad = marked_grad
    backward = torch.Tensor.backward

    def marked_backward(self: Any, *a: Any, **kw: Any) -> Any:
        label = PHASES[4] if kw.get("inputs") is None else "actor backward"
        with torch.profiler.record_function(label):
            return backward(self, *a, **kw)

    torch.Tensor.backward = marked_backward  # type: ignore[method-assign]


def profile(threads: int, cycles: int, study_file: Path) -> dict[str, Any]:
    import torch
    from torch.profiler import ProfilerActivity

    from benchmarks.bench_colocation import study_agent

    agent, batch = study_agent(threads, study_file)
    update = type(agent).update
    for _ in range(2):
        update(agent, batch)
    instrument(agent)
    for _ in range(2):
        update(agent, batch)
    t0 = time.perf_counter()
    with torch.profiler.profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(2 * cycles):
            with torch.profiler.record_function("update"):
                update(agent, batch)
    wall = (time.perf_counter() - t0) / (2 * cycles)
    t0 = time.perf_counter()
    for _ in range(2 * cycles):
        update(agent, batch)
    bare = (time.perf_counter() - t0) / (2 * cycles)

    n = 2 * cycles
    events = prof.key_averages()
    phases: dict[str, float] = defaultdict(float)
    kinds: dict[str, float] = defaultdict(float)
    ops: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for e in events:
        if e.key in PHASES or e.key in ("actor backward", "update"):
            phases[e.key] += e.cpu_time_total / 1e6 / n
        elif "::" in e.key and not e.key.startswith(("autograd::", "Optimizer.")):
            k = kind_of(e.key)
            kinds[k] += e.self_cpu_time_total / 1e6 / n
            ops[k].append((e.self_cpu_time_total / 1e6 / n, e.key))
    # The actor's backward runs inside the actor phase: not counted twice.
    phases.pop("actor backward", None)
    phases[PHASES[1]] = phases.get(PHASES[0], 0.0) + phases.get(PHASES[2], 0.0)
    total = phases.pop("update")
    inside = sum(v for k, v in phases.items() if k not in (PHASES[0], PHASES[2]))
    # Nested marks (an optimiser step inside actor + alpha) are counted in both: say so.
    return {
        "threads": threads,
        "cycles": cycles,
        "image_size": agent.spec.image_shape[-1],
        "precision": agent.precision,
        "s_per_update_profiled": wall,
        "s_per_update_unprofiled": bare,
        "update_marked_s": total,
        "phases_s": dict(phases),
        "phases_sum_s": inside,
        "kinds_self_s": dict(kinds),
        "top_ops": {k: sorted(v, reverse=True)[:4] for k, v in ops.items()},
    }


def _markdown(r: dict[str, Any]) -> str:
    total = r["update_marked_s"]
    px = r.get("image_size", 84)
    lines = [
        SECTION,
        "",
        f"Command: `{r['command']}`. Machine: {r['machine']}. Date: {r['date']}. torch "
        f"{r['torch']}, {r['threads']} threads, malloc tuned. Panda SAC-AE + decoder + MVD "
        f"(paper variant), 3 cameras {px}x{px}, batch 128, {r.get('precision', 'bfloat16')} "
        "(agent.precision resolved); means over "
        f"{r['cycles']} odd/even cycles. An update takes {r['s_per_update_unprofiled']:.3f} s "
        f"unprofiled, {r['s_per_update_profiled']:.3f} s under the profiler.",
        "",
        "By phase (wall time inside each marked part; the forward row holds the encoding and "
        "the row below it; the optimiser steps of actor + α are counted in both rows):",
        "",
        "| phase | s / update | share |",
        "|---|---|---|",
    ]
    for name in PHASES:
        s = r["phases_s"].get(name, 0.0)
        lines.append(f"| {name} | {s:.3f} | {s / total:.0%} |")
    lines += [
        f"| the whole update | {total:.3f} | 100% |",
        "",
        "By op kind (self CPU time of the ops, aten and oneDNN, with the largest):",
        "",
        "| kind | s / update | share | largest ops |",
        "|---|---|---|---|",
    ]
    kinds = sorted(r["kinds_self_s"].items(), key=lambda kv: -kv[1])
    for k, s in kinds:
        top = ", ".join(f"{name.split('::', 1)[1]} {t:.3f}" for t, name in r["top_ops"][k][:3])
        lines.append(f"| {k} | {s:.3f} | {s / total:.0%} | {top} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument(
        "--study",
        type=Path,
        default=ROOT / "studies" / "panda-reach-cpu.toml",
        help="the study whose MVD run's update is profiled (its config: image size, batch)",
    )
    ap.add_argument("--write-md", action="store_true")
    ap.add_argument("--render", action="store_true", help="only render the saved JSON")
    args = ap.parse_args()

    def measure() -> dict[str, Any]:
        import torch

        torch.set_num_threads(args.threads)
        return profile(args.threads, args.cycles, args.study) | {
            "command": "benchmarks/profile_update.py " + " ".join(sys.argv[1:]),
            "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": machine(),
            "torch": torch.__version__,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        }

    import tomllib

    px = tomllib.loads(args.study.read_text()).get("config", {}).get("env", {}).get("image_size")
    tag = "" if px in (None, 84) else f"_{px}px"
    r = measured_or_saved(
        RESULTS_DIR / f"profile_update_{args.threads}t{tag}.json", args.render, measure
    )
    section = SECTION if not tag else f"{SECTION[:-1]}, {px} px)"
    publish(_markdown(r).replace(SECTION, section, 1), section, args.write_md, ROOT)


if __name__ == "__main__":
    main()
