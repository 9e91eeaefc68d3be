"""Fixtures shared by the test modules (helpers that are plain functions live in
`agent_helpers.py`, `cluster_helpers.py` and `protocol_helpers.py`)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

CLUSTER_MODULES = frozenset({
    "test_cluster", "test_faults", "test_multihost", "test_niceness", "test_runs_access",
    "test_runs_cluster", "test_runs_fresh", "test_runs_join_remote", "test_runs_orphans",
    "test_serve_follow", "test_study", "test_sweep",
})  # fmt: skip
"""Modules whose tests run whole clusters of processes (`up`, routers, studies)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """`make test` runs on two pytest-xdist workers with `--dist loadgroup`: the cluster tests
    are one group, so they run one at a time on one worker (each already keeps both cores
    busy and waits on wall-clock timeouts) while the other worker takes the in-process tests."""
    for item in items:
        if item.module is not None and item.module.__name__ in CLUSTER_MODULES:
            item.add_marker(pytest.mark.xdist_group("clusters"))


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
