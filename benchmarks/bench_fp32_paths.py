"""Each conv layer of the Panda update in fp32, every way torch can run it here (issue 31).

    .venv/bin/python benchmarks/bench_fp32_paths.py [--sizes 84 32] [--threads 1 2]
        [--images 384] [--rounds 7] [--write-md]

For every layer of the panda-reach preset's encoder and decoder (32 filters, 4 layers, 3-channel
frames) at each image size, forward + backward (input and weight gradients, as the update takes
them) of one batch of `--images` images (384 = batch 128 x 3 cameras: one encoder pass of an MVD
update), timed for each way of computing the same numbers:
- encoder convs: the fused oneDNN conv+ReLU in channels_last (`mvd.kernels.conv_relu`'s path),
  plain `conv2d` + ReLU in NCHW, and in channels_last;
- decoder stride-1 deconvs: the fused path (the equivalent conv on the input padded by k - 1),
  `conv_transpose2d` + ReLU in NCHW and in channels_last, and pad + conv2d in NCHW;
- the decoder's last deconv (stride 2, 3 channels out): `conv_transpose2d` NCHW vs channels_last;
- the encoder head's Linear on the last map: NCHW flatten vs the channels_last map with the
  weight's columns reordered per call (`linear_norm_tanh`) vs reordered once (cached).
The variants of one layer run interleaved, round after round (`--rounds`, the median of each
taken), so a load that comes and goes hits them alike. Results:
benchmarks/results/fp32_paths.json; Markdown on stdout (`--write-md`: BENCHMARKS.md).
"""

# ruff: noqa: N812
from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_section  # noqa: E402
from mvd.kernels import _ConvReLU  # noqa: E402
from mvd.nets import Encoder  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "fp32_paths.json"
SECTION = "## fp32 paths per layer (benchmarks/bench_fp32_paths.py, issue 31)"
CL = torch.channels_last
Step = Callable[[], None]


def _backward(y: torch.Tensor, *leaves: torch.Tensor) -> None:
    torch.autograd.grad(y, [t for t in leaves if t.requires_grad], torch.ones_like(y))


def conv_variants(
    x_nchw: torch.Tensor, w: torch.Tensor, b: torch.Tensor, stride: int, input_grad: bool
) -> dict[str, Step]:
    x_cl = x_nchw.contiguous(memory_format=CL).requires_grad_(input_grad)
    x_nchw = x_nchw.clone().requires_grad_(input_grad)
    w_nchw = w.clone().requires_grad_(True)
    w_cl = w.contiguous(memory_format=CL).requires_grad_(True)
    b = b.clone().requires_grad_(True)

    def fused() -> None:
        _backward(_ConvReLU.apply(x_cl, w_cl, b, stride), x_cl, w_cl, b)

    def plain(x: torch.Tensor, wt: torch.Tensor) -> Step:
        return lambda: _backward(F.relu(F.conv2d(x, wt, b, stride)), x, wt, b)

    return {
        "fused oneDNN, channels_last": fused,
        "conv2d + relu, NCHW": plain(x_nchw, w_nchw),
        "conv2d + relu, channels_last": plain(x_cl, w_cl),
    }


def deconv_variants(h_nchw: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> dict[str, Step]:
    """Stride-1 3x3 transposed conv + ReLU (w: (in, out, k, k))."""
    k = w.shape[2]
    h_cl = h_nchw.contiguous(memory_format=CL).requires_grad_(True)
    h_nchw = h_nchw.clone().requires_grad_(True)
    wt = w.clone().requires_grad_(True)
    wt_cl = w.contiguous(memory_format=CL).requires_grad_(True)
    b = b.clone().requires_grad_(True)

    def as_conv(x: torch.Tensor, layout: torch.memory_format, fused: bool) -> Step:
        def step() -> None:
            wc = wt.transpose(0, 1).flip(2, 3).contiguous(memory_format=layout)
            xp = F.pad(x, [k - 1] * 4).contiguous(memory_format=layout)
            y = _ConvReLU.apply(xp, wc, b, 1) if fused else F.relu(F.conv2d(xp, wc, b))
            _backward(y, x, wt, b)

        return step

    def transposed(x: torch.Tensor, weight: torch.Tensor) -> Step:
        return lambda: _backward(F.relu(F.conv_transpose2d(x, weight, b)), x, weight, b)

    return {
        "fused pad + conv, channels_last (now)": as_conv(h_cl, CL, True),
        "conv_transpose2d + relu, NCHW": transposed(h_nchw, wt),
        "conv_transpose2d + relu, channels_last": transposed(h_cl, wt_cl),
        "pad + conv2d + relu, NCHW": as_conv(h_nchw, torch.contiguous_format, False),
    }


def out_deconv_variants(
    h_nchw: torch.Tensor, w: torch.Tensor, b: torch.Tensor, output_padding: int
) -> dict[str, Step]:
    h_cl = h_nchw.contiguous(memory_format=CL).requires_grad_(True)
    h_nchw = h_nchw.clone().requires_grad_(True)
    wt, wt_cl = w.clone().requires_grad_(True), w.contiguous(memory_format=CL).requires_grad_(True)
    b = b.clone().requires_grad_(True)

    def run(x: torch.Tensor, weight: torch.Tensor) -> Step:
        return lambda: _backward(
            F.conv_transpose2d(x, weight, b, 2, output_padding=output_padding), x, weight, b
        )

    return {
        "conv_transpose2d, NCHW": run(h_nchw, wt),
        "conv_transpose2d, channels_last (now)": run(h_cl, wt_cl),
    }


def head_variants(h_nchw: torch.Tensor, w: torch.Tensor, bias: torch.Tensor) -> dict[str, Step]:
    _, c, hh, ww = h_nchw.shape
    h_cl = h_nchw.contiguous(memory_format=CL).requires_grad_(True)
    h_nchw = h_nchw.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)
    w_hwc = w.detach().view(-1, c, hh, ww).permute(0, 2, 3, 1).reshape(-1, c * hh * ww)
    w_hwc.requires_grad_(True)

    def nchw() -> None:
        _backward(F.linear(h_nchw.flatten(1), w, bias), h_nchw, w)

    def reordered() -> None:
        wr = w.view(-1, c, hh, ww).permute(0, 2, 3, 1).reshape(-1, c * hh * ww)
        _backward(F.linear(h_cl.permute(0, 2, 3, 1).flatten(1), wr, bias), h_cl, w)

    def cached() -> None:
        _backward(F.linear(h_cl.permute(0, 2, 3, 1).flatten(1), w_hwc, bias), h_cl, w_hwc)

    return {
        "flatten NCHW": nchw,
        "channels_last, weight reordered per call (now)": reordered,
        "channels_last, weight reordered once": cached,
    }


def layers(size: int, images: int, gen: torch.Generator) -> list[tuple[str, dict[str, Step]]]:
    """(layer name, its variants) for the panda-reach networks at `size` px."""
    enc = Encoder((3, size, size), 50, num_filters=32, num_layers=4)
    out: list[tuple[str, dict[str, Step]]] = []
    x = torch.rand(images, 3, size, size, generator=gen)
    for k, conv in enumerate(enc.convs):
        assert isinstance(conv, torch.nn.Conv2d)
        w = torch.randn(conv.weight.shape, generator=gen) * 0.1
        b = torch.zeros(conv.weight.shape[0])
        stride = conv.stride[0]
        out.append(
            (
                f"encoder conv {k + 1} ({x.shape[1]}->{w.shape[0]}, stride {stride}, "
                f"{x.shape[2]} px in)",
                conv_variants(x, w, b, stride, input_grad=k > 0),
            )
        )
        x = F.relu(F.conv2d(x, w, b, stride))
    f, hh, ww = enc.conv_shape
    out.append(
        (
            f"encoder head Linear ({f * hh * ww}->50)",
            head_variants(x, torch.randn(50, f * hh * ww, generator=gen) * 0.01, torch.zeros(50)),
        )
    )
    h = x
    for k in range(3):
        w = torch.randn(f, f, 3, 3, generator=gen) * 0.1
        out.append(
            (
                f"decoder deconv {k + 1} (stride 1, {h.shape[2]} px in)",
                deconv_variants(h, w, torch.zeros(f)),
            )
        )
        h = F.relu(F.conv_transpose2d(h, w))
    pad = size - (2 * (h.shape[2] - 1) + 3)
    w = torch.randn(f, 3, 3, 3, generator=gen) * 0.1
    out.append(
        (
            f"decoder out deconv (stride 2, {h.shape[2]} px in)",
            out_deconv_variants(h, w, torch.zeros(3), pad),
        )
    )
    return out


def time_interleaved(variants: dict[str, Step], rounds: int, reps: int) -> dict[str, float]:
    """Median seconds per call of each variant, the variants taking turns within each round."""
    for step in variants.values():  # warm-up: oneDNN primitive caches, allocator
        step()
        step()
    seen: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for name, step in variants.items():
            t0 = time.perf_counter()
            for _ in range(reps):
                step()
            seen[name].append((time.perf_counter() - t0) / reps)
    return {k: statistics.median(v) for k, v in seen.items()}


def update_flops(threads: int) -> dict[str, float]:
    """GFLOP of one Panda MVD update (mean of an odd/even cycle): ours (`Agent.update`, every
    camera encoded once) and the official code's structure (`mvd.agents.reference_update`), fp32,
    counted by torch's FlopCounterMode (convs and matmuls, forward and backward; the fused
    conv+ReLU has no formula, so the same math is counted unfused), in all and by op."""
    from benchmarks.bench_learner import Case, _setup, flops_by_op

    out: dict[str, float] = {}
    for mode in ("fused", "naive"):
        agent, batch, update = _setup(Case("panda", mode, "float32", threads))
        update(agent, batch)  # warm-up
        ops = flops_by_op(update, agent, batch)
        out[mode] = sum(ops.values()) / 1e9
        out |= {f"{mode} {op}": n / 1e9 for op, n in ops.items()}
    return out


def gemm_peak(threads: int) -> float:
    """GFLOP/s of a 2048^2 fp32 matmul: this CPU's practical fp32 peak at `threads`."""
    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(2):
        a @ b
    n, t0 = 8, time.perf_counter()
    for _ in range(n):
        a @ b
    return 2 * 2048**3 / ((time.perf_counter() - t0) / n) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[84, 32])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--images", type=int, default=384)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--write-md", action="store_true")
    ap.add_argument("--no-flops", action="store_true", help="skip the update's FLOP count")
    args = ap.parse_args()
    peaks = {t: round(gemm_peak(t), 1) for t in args.threads}
    print(f"fp32 matmul peak (GFLOP/s by threads): {peaks}", flush=True)
    flops = {} if args.no_flops else {k: round(v, 1) for k, v in update_flops(2).items()}
    if flops:
        print(
            f"Panda MVD update, GFLOP: ours {flops['fused']}, official structure {flops['naive']}",
            flush=True,
        )
    gen = torch.Generator().manual_seed(0)
    results: list[dict[str, object]] = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for size in args.sizes:
            for layer, variants in layers(size, args.images, gen):
                t = time_interleaved(variants, args.rounds, args.reps)
                results.append(
                    {
                        "size": size,
                        "threads": threads,
                        "layer": layer,
                        "ms": {k: round(v * 1e3, 2) for k, v in t.items()},
                    }
                )
                best = min(t, key=lambda k: t[k])
                print(
                    f"{threads}t {size}px {layer}: "
                    + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in t.items())
                    + f"  -> {best}",
                    flush=True,
                )
    when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    info = {
        "peaks_gflops": peaks,
        "update_gflop": flops,
        "when": when,
        "machine": machine(),
        "torch": torch.__version__,
        "images": args.images,
        "results": results,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(info, indent=1) + "\n")
    md = [
        SECTION,
        "",
        f"`benchmarks/bench_fp32_paths.py --sizes {' '.join(map(str, args.sizes))} --threads "
        f"{' '.join(map(str, args.threads))}` ({when}; {info['machine']}; torch "
        f"{torch.__version__}). Forward + backward of one layer on {args.images} images (batch "
        "128 x 3 cameras), ms, median of interleaved rounds; best in bold.",
        "",
        "fp32 matmul peak (2048^2): "
        + ", ".join(f"{v} GFLOP/s on {k} thread(s)" for k, v in peaks.items())
        + ".",
        *(
            [
                "One Panda MVD update (84 px, batch 128, FlopCounterMode), GFLOP: "
                + ", ".join(f"{k} {v}" for k, v in flops.items())
                + " (fused = ours, naive = the official code's structure)."
            ]
            if flops
            else []
        ),
        "",
    ]
    for r in results:
        ms = r["ms"]
        assert isinstance(ms, dict)
        best = min(ms, key=lambda k: ms[k])
        cells = ", ".join(f"**{k} {v}**" if k == best else f"{k} {v}" for k, v in ms.items())
        md.append(f"- {r['threads']} thread(s), {r['size']} px, {r['layer']}: {cells}")
    text = "\n".join(md) + "\n"
    print(text)
    if args.write_md:
        write_section(ROOT / "BENCHMARKS.md", SECTION, text)


if __name__ == "__main__":
    main()
