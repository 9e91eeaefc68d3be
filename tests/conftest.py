"""Fixtures shared by the test modules (helpers that are plain functions live in
`agent_helpers.py`, `cluster_helpers.py` and `protocol_helpers.py`)."""

from __future__ import annotations

import gc
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from netns_helpers import Hosts, Procs, make_hosts

CLUSTER_GROUPS = {
    "clusters-a": (
        "test_cluster",
        "test_multihost",
        "test_niceness",
        "test_runs_cluster",
        "test_runs_fresh",
        "test_partition",
    ),
    "clusters-b": (
        "test_faults",
        "test_runs_access",
        "test_runs_join_remote",
        "test_runs_orphans",
        "test_serve_follow",
        "test_study",
        "test_sweep",
        "test_chaos",
    ),
}
"""Modules whose tests run whole clusters of processes (`up`, routers, studies), in two groups
of about equal time (measured with --durations)."""
GROUP_OF = {m: g for g, mods in CLUSTER_GROUPS.items() for m in mods}
SYSTEM = {*GROUP_OF, "test_learning", "test_slurm", "test_lossy_link"}
"""Modules of system tests (marked `system`: `make test-quick` leaves them out): clusters,
learning, Slurm, a lossy link. About four fifths of the suite's time."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """`make test` runs on two pytest-xdist workers with `--dist loadgroup`. Each group runs on
    one worker, its tests one at a time in file order: every module is a group of its own, as
    a serial run sees it (module fixtures such as an env that several tests reset in turn, or a
    Zenoh hub, keep their order), and the cluster modules are two groups, one per worker, so
    that never two clusters of a group start at once."""
    for item in items:
        owner = item.module if isinstance(item, pytest.Function) else None
        module = owner.__name__ if owner is not None else item.nodeid
        item.add_marker(pytest.mark.xdist_group(GROUP_OF.get(module, module)))
        if module in SYSTEM:
            item.add_marker(pytest.mark.system)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The test processes (the xdist workers, with torch loaded) exit without the shutdown's
    garbage collections, as the system's own processes do
    (`runtime.process.exit_without_final_gc`)."""
    gc.freeze()


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread in the test process (the processes a test starts set their own):
    the tests' tiny networks gain nothing from 2 threads, and on a shared 2-core machine
    OpenMP's spin-waiting makes them up to 10x slower under load. A role sets its threads
    itself (`runtime.process.torch_threads`), never a library object, so nothing else does."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Processes a test starts, stopped (SIGTERM, then SIGKILL) at its end."""
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.stop_all()


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """Two hosts in network namespaces (netns_helpers.Hosts); skips without root or ip."""
    yield from make_hosts()
