"""Fixtures shared by the test modules (helpers that are plain functions live in
`agent_helpers.py`, `cluster_helpers.py` and `protocol_helpers.py`)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread in the test process (the processes a test starts set their own):
    the tests' tiny networks gain nothing from 2 threads, and on a shared 2-core machine
    OpenMP's spin-waiting makes them up to 10x slower under load. A role sets its threads
    itself (`mvd.process.torch_threads`), never a library object, so nothing else does."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
