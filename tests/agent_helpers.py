"""Tiny agent settings and random batches shared by the agent tests."""

from __future__ import annotations

from typing import TypeVar

import pytest
from torch import nn

from mvd import kernels
from mvd.config import AgentConfig
from mvd.types import Batch, ObsSpec, random_batch

needs_bf16 = pytest.mark.skipif(
    not kernels._CPU_BF16, reason="this CPU has no oneDNN bf16 convolution (AVX2 only)"
)
"""For tests of the bf16 compute path itself: an explicit agent.precision='bfloat16' is a
ConfigError on such a CPU (see test_precision_resolves_to_what_the_hardware_computes)."""

TINY = AgentConfig(
    hidden_dim=32,
    feature_dim=8,
    num_filters=8,
    num_conv_layers=2,
    batch_size=8,
    precision="float32",
    channels_last=False,
)
CAMS3 = ("first_person", "third_person_front", "third_person_side")
B = 8

_Net = TypeVar("_Net", bound=nn.Module)


def net(nets: nn.ModuleDict, name: str, kind: type[_Net]) -> _Net:
    """`nets[name]`, checked to be a `kind` (and typed as one)."""
    m = nets[name]
    assert isinstance(m, kind), f"{name} is a {type(m).__name__}, not a {kind.__name__}"
    return m


def make_batch(spec: ObsSpec, seed: int = 0, size: int = B) -> Batch:
    return random_batch(spec, size, seed)
