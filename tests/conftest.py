"""Fixtures shared by the test modules (helpers that are plain functions live in
`agent_helpers.py`, `cluster_helpers.py` and `protocol_helpers.py`)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for a module of tiny-network tests, restored afterwards: tiny nets
    gain nothing from 2 threads, and on a shared 2-core machine OpenMP's spin-waiting makes
    them 10x slower under load. Use: `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
