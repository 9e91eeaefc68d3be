"""Does `torch.compile` pay for the update's conv trunk on this CPU? (issue 19)

    .venv/bin/python benchmarks/bench_compile.py [--threads 2] [--rounds 5] [--write-md]
    .venv/bin/python benchmarks/bench_compile.py --threads 2 --render --write-md  # saved JSON

The encoder's conv trunk (4 unpadded 3x3 convs + ReLU, 32 filters) forward and backward is
about 60 % of the Panda MVD update (BENCHMARKS.md, "Where the update's time goes"). This times
one trunk pass over the study's batch (128 samples x 3 cameras at 84 px, bf16, channels_last,
as the learner's agent runs it) with a random upstream gradient, four ways:
- `production`: `Encoder.conv_features` as the agent calls it (one oneDNN conv+ReLU kernel per
  layer forward, `threshold_backward` + `convolution_backward` per layer backward);
- `eager_unfused`: the same math as plain `F.relu(F.conv2d(...))`;
- `compiled_unfused`: that function through `torch.compile` (inductor, default mode);
- `compiled_production`: `conv_features` through `torch.compile` (the custom autograd function
  and the oneDNN op included; a failure to compile is recorded, not raised).
Variants run interleaved, one timing of `--steps` passes each per round; each reports its
median and best round. Compile time is the first call's wall time. Results:
benchmarks/results/compile_<threads>t.json; Markdown on stdout (`--write-md`: BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, measured_or_saved, publish  # noqa: E402

RESULTS_DIR = ROOT / "benchmarks" / "results"
SECTION = "## torch.compile on the conv trunk (benchmarks/bench_compile.py, issue 19)"


def variants(threads: int) -> tuple[dict[str, Callable[[], None]], dict[str, Any]]:
    """{name: one forward + backward pass} and what failed to build, on the study's encoder."""
    import torch
    import torch.nn.functional as F  # noqa: N812

    from benchmarks.bench_colocation import study_agent

    agent, batch = study_agent(threads)
    enc = agent.state.encoders["shared"]
    convs = list(enc.convs)
    obs = torch.cat(list(batch.obs.values()))  # every camera at once, as the agent encodes
    x_u8 = obs.contiguous(memory_format=torch.channels_last)

    def unfused(x: torch.Tensor) -> torch.Tensor:
        h = x.to(torch.bfloat16)
        for k, conv in enumerate(convs):
            w = conv.weight * (1.0 / 255.0) if k == 0 else conv.weight
            h = F.relu(F.conv2d(h, w.to(h.dtype), conv.bias.to(h.dtype), conv.stride))
        return h

    def production(x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = enc.conv_features(x)
        return out

    grad: dict[str, torch.Tensor] = {}

    def step(fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        def once() -> None:
            for conv in convs:
                conv.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                h = fn(x_u8)
            g = grad.setdefault(str(h.shape), torch.randn(h.shape).to(h.dtype))
            h.backward(g.contiguous(memory_format=torch.channels_last))

        return once

    out: dict[str, Callable[[], None]] = {
        "production": step(production),
        "eager_unfused": step(unfused),
    }
    info: dict[str, Any] = {"compile_s": {}, "failed": {}}
    for name, fn in (("compiled_unfused", unfused), ("compiled_production", production)):
        compiled = step(torch.compile(fn))
        t0 = time.perf_counter()
        try:
            compiled()
            compiled()  # the backward graph compiles on the first backward
        except Exception as e:  # recorded: the point is whether it compiles at all
            info["failed"][name] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
            continue
        info["compile_s"][name] = time.perf_counter() - t0
        out[name] = compiled
    return out, info


def run(threads: int, rounds: int, steps: int) -> dict[str, Any]:
    import torch

    fns, info = variants(threads)
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(steps):
                fn()
            times[name].append((time.perf_counter() - t0) / steps)
    return {
        "threads": threads,
        "rounds": rounds,
        "steps_per_round": steps,
        "s_per_pass": {
            k: {"median": statistics.median(v), "best": min(v), "all": v} for k, v in times.items()
        },
        **info,
        "command": " ".join(["benchmarks/bench_compile.py", *sys.argv[1:]]),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "torch": torch.__version__,
    }


def markdown(r: dict[str, Any]) -> str:
    base = r["s_per_pass"]["production"]["median"]
    lines = [
        SECTION,
        "",
        f"`{r['command']}` ({r['date']}; {r['machine']}; torch {r['torch']}; "
        f"{r['threads']} thread(s), {r['rounds']} interleaved rounds of "
        f"{r['steps_per_round']} passes).",
        "",
        "One forward + backward pass of the encoder's conv trunk over the study's batch "
        "(384 images at 84 px, bf16, channels_last) with a random upstream gradient.",
        "",
        "| variant | median s/pass | best s/pass | vs production | compile s |",
        "|---|---|---|---|---|",
    ]
    for name, t in r["s_per_pass"].items():
        c = r["compile_s"].get(name)
        lines.append(
            f"| {name} | {t['median']:.3f} | {t['best']:.3f} | {t['median'] / base:.2f}x | "
            f"{'' if c is None else f'{c:.0f}'} |"
        )
    for name, why in r["failed"].items():
        lines.append(f"| {name} | failed to compile: {why} | | | |")
    compiled = {k: v["median"] / base for k, v in r["s_per_pass"].items() if "compiled" in k}
    if compiled:
        best = min(compiled, key=lambda k: compiled[k])
        verdict = (
            "torch.compile does not pay here: the update stays eager"
            if compiled[best] >= 0.97
            else f"{best} is {1 / compiled[best]:.2f}x faster: worth wiring into the update"
        )
        lines += [
            "",
            f"Reading: the best compiled variant ({best}) takes {compiled[best]:.2f}x "
            f"production's time; {verdict}.",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--write-md", action="store_true")
    ap.add_argument("--render", action="store_true", help="only render the saved JSON")
    args = ap.parse_args()
    r = measured_or_saved(
        RESULTS_DIR / f"compile_{args.threads}t.json",
        args.render,
        lambda: run(args.threads, args.rounds, args.steps),
    )
    publish(markdown(r), SECTION, args.write_md, ROOT)


if __name__ == "__main__":
    main()
