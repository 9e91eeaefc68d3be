"""The CPU kernels under the networks and what the hardware computes: the fused oneDNN
conv+ReLU (`conv_relu`, bitwise the unfused pair), the input layout and dtype of the convs
(`conv_input`), whether this CPU or GPU computes bfloat16 fast (`resolve_precision`, which
`agent.precision="auto"` follows). The CPU's model name is `mvd.hardware` (no torch).
Measurements of these paths: BENCHMARKS.md ("fp32 paths per layer")."""

# torch's `F`:
# ruff: noqa: N812

from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _onednn_fusion_available() -> bool:
    try:
        return bool(
            torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
        )
    except (AttributeError, RuntimeError):
        return False


_ONEDNN_FUSION = _onednn_fusion_available()


def _cpu_bf16() -> tuple[bool, bool]:
    """(oneDNN computes bf16 convs on this CPU, it has bf16 units too: AMX or AVX512-BF16)."""
    try:
        computes = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        computes = False
    try:
        units = bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except (AttributeError, RuntimeError):
        units = False
    return computes, computes and units


_CPU_BF16, _CPU_BF16_FAST = _cpu_bf16()
"""Without oneDNN's bf16 (it needs AVX-512 BW/VL/DQ or AVX-NE-CONVERT) a bf16 conv takes aten's
reference path: 13x an fp32 conv on an AVX2-only EPYC (measured, 384 x 3 x 84 x 84, 3x3 stride 2);
with it but no bf16 units oneDNN emulates bf16 and fp32 is the faster choice."""


def resolve_precision(precision: str, device: torch.device | str) -> Literal["float32", "bfloat16"]:
    """The compute dtype of `agent.precision` on `device`: 'auto' is bfloat16 where the hardware
    computes it fast (a CUDA GPU with bf16, a CPU with AMX or AVX512-BF16 under oneDNN), else
    float32. An explicit 'bfloat16' the device cannot compute is a ConfigError (the fused conv
    kernels would fail on the first update; aten's fallback is an order of magnitude slower)."""
    from mvd.config import ConfigError

    if precision == "float32":
        return "float32"
    if torch.device(device).type == "cuda":
        has = fast = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        what = "this GPU has no bfloat16"
    else:
        has, fast = _CPU_BF16, _CPU_BF16_FAST
        what = (
            f"this CPU ({torch.backends.cpu.get_cpu_capability()}) has no oneDNN bfloat16 "
            "convolution (it needs AVX-512 BW/VL/DQ or AVX-NE-CONVERT)"
        )
    if precision == "auto":
        return "bfloat16" if fast else "float32"
    if not has:
        raise ConfigError(
            f"agent.precision='bfloat16' is invalid here: {what}; allowed: 'float32' or 'auto' "
            "(bfloat16 where the hardware has it)"
        )
    return "bfloat16"


class _ConvReLU(torch.autograd.Function):
    """relu(conv2d(x, w, b, stride)) (unpadded) as ONE oneDNN kernel (a conv with a ReLU post-op).

    On this CPU a separate ReLU pass over a bf16 activation costs about as much as the conv
    itself (both memory-bound), so the fused forward nearly halves a conv layer. The backward is
    what autograd runs for the unfused pair: the ReLU mask, then `aten.convolution_backward`.
    Bitwise equal to the unfused pair (ReLU commutes with the output rounding).
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor, stride: int) -> Tensor:
        y = torch.ops.mkldnn._convolution_pointwise(
            x, weight, bias, [0, 0], [stride] * 2, [1, 1], 1, "relu", [], ""
        )
        ctx.save_for_backward(x, weight, y)
        ctx.stride = stride
        return y

    @staticmethod
    def backward(ctx: Any, grad_y: Tensor) -> tuple[Tensor | None, ...]:
        x, weight, y = ctx.saved_tensors
        # The incoming gradient may be NCHW (e.g. from the flatten before the Linear head):
        # in the forward's layout the mask and the conv backward avoid slow strided paths.
        grad_y = grad_y.contiguous(memory_format=torch.channels_last)
        grad = torch.ops.aten.threshold_backward(grad_y, y, 0)
        gx, gw, gb = torch.ops.aten.convolution_backward(
            grad,
            x,
            weight,
            [weight.shape[0]],
            [ctx.stride] * 2,
            [0, 0],
            [1, 1],
            False,
            [0, 0],
            1,
            list(ctx.needs_input_grad[:3]),
        )
        return gx, gw, gb, None


def conv_relu(conv: nn.Conv2d | nn.ConvTranspose2d, x: Tensor, *, scale: float = 1.0) -> Tensor:
    """relu(conv(scale * x)) for the unpadded 3x3 layers of `Encoder` and `Decoder`.

    `scale` is folded into the (small) weight instead of a pass over the (large) input.

    For channels_last CPU tensors (the optimised path) one fused oneDNN kernel; a stride-1
    transposed conv runs as the equivalent conv on the input zero-padded by k - 1 (weights
    flipped, in/out swapped): in bf16 oneDNN's weight gradient of an unpadded conv is ~6x
    faster than a transposed or padded one's. Otherwise (NCHW, CUDA) the plain pair.
    """
    transposed = isinstance(conv, nn.ConvTranspose2d)
    fusable = (
        _ONEDNN_FUSION
        and x.device.type == "cpu"
        and (x.dtype == torch.float32 or (x.dtype == torch.bfloat16 and _CPU_BF16))
        and x.dim() == 4
        and x.is_contiguous(memory_format=torch.channels_last)
        and conv.bias is not None
        and conv.padding == (0, 0)
        and conv.dilation == (1, 1)
        and conv.groups == 1
        # fp32 stride-1 deconvs: oneDNN's own transposed conv is 10-25 % faster than the padded
        # conv at the small study's 32 px and as fast at 84 px (BENCHMARKS.md, fp32 paths per
        # layer); the padded-conv trick is for bf16 weight gradients
        and (
            not transposed
            or (
                conv.stride == (1, 1)
                and conv.output_padding == (0, 0)
                and x.dtype == torch.bfloat16
            )
        )
    )
    weight = conv.weight if scale == 1.0 else conv.weight * scale
    if not fusable:
        if transposed:
            assert scale == 1.0, "no scale for transposed convs"
            return F.relu(conv(x))
        return F.relu(F.conv2d(x, weight, conv.bias, conv.stride))
    assert conv.bias is not None
    w, b = weight.to(x.dtype), conv.bias.to(x.dtype)  # the casts autocast would make
    if transposed:  # (in, out, k, k) -> (out, in, k, k), spatially flipped
        w = w.transpose(0, 1).flip(2, 3).contiguous(memory_format=torch.channels_last)
        x = F.pad(x, [conv.kernel_size[0] - 1] * 4).contiguous(memory_format=torch.channels_last)
    out: Tensor = _ConvReLU.apply(x, w, b, conv.stride[0])
    return out


def conv_input(pixels: Tensor, *, channels_last: bool) -> Tensor:
    """Images (..., C, H, W) as the convs take them: in the autocast dtype (bf16: 0..255 are
    exact in it; the 1/255 lives in the first conv's weight) or fp32, and with every image's
    channels innermost in memory if `channels_last` (for 4-D batches: torch.channels_last).

    A no-op for a tensor already so (`Encoder.conv_features` calls it on its input): the agent
    converts each batch of an update once, and every encoder that reads it takes it as it is.
    """
    dev = pixels.device.type
    dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else torch.float32
    if channels_last:  # the layout first, on the 1-byte pixels; the cast keeps the strides
        pixels = pixels.movedim(-3, -1).contiguous().movedim(-1, -3)
    else:
        pixels = pixels.contiguous()
    return pixels.to(dtype)


__all__ = ["conv_input", "conv_relu", "resolve_precision"]
