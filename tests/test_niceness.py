"""Niced sessions: a child in its own session is niced against other sessions too (autogroup);
`up` runs its learner first (the other roles' sessions nicer)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.supervisor import ROLE_NICE, Child, Supervisor, nice_session, role_nice
from mvd.config import preset

AUTOGROUP = Path("/proc/self/autogroup")


@pytest.mark.skipif(not AUTOGROUP.exists(), reason="no scheduler autogroups on this kernel")
def test_a_new_session_gets_the_nice_value_of_its_autogroup() -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(30)"], start_new_session=True
    )
    try:
        nice_session(child.pid, 7)
        text = Path(f"/proc/{child.pid}/autogroup").read_text()
        assert text.strip().endswith("nice 7"), text
        own = AUTOGROUP.read_text().split()  # empty where this process sits in a cgroup's group
        if own:
            assert text.split()[0] != own[0]  # its own group
    finally:
        child.kill()
        child.wait(timeout=10)


def test_a_missing_process_is_ignored() -> None:
    nice_session(2**22 + 12345, 5)  # no such pid: nothing raised


def test_the_learner_keeps_the_supervisors_nice_and_the_other_roles_run_nicer() -> None:
    assert role_nice("learner", 0) == 0 and role_nice("learner", 10) == 10
    assert role_nice("actor", 0) == role_nice("evaluator", 0) == ROLE_NICE["actor"] > 0
    assert role_nice("actor", 10) == role_nice("evaluator", 15) == 19  # clamped
    assert role_nice("learner", 19) == role_nice("actor", 19) == 19
    with pytest.raises(KeyError):
        role_nice("router", 0)


def test_up_gives_each_child_its_roles_nice(tmp_path: Path) -> None:
    cfg = preset("smoke", runs_dir=str(tmp_path), actor={"num_actors": 2})
    sup = Supervisor(cfg)
    own = os.getpriority(os.PRIO_PROCESS, 0)
    assert sup.learner.nice == own
    others = [*sup.actors, *sup.evaluators]
    assert len(others) >= 3 and {c.nice for c in others} == {min(19, own + ROLE_NICE["actor"])}


@pytest.mark.skipif(not AUTOGROUP.exists(), reason="no scheduler autogroups on this kernel")
def test_a_started_child_runs_at_its_nice(tmp_path: Path) -> None:
    child = Child(
        "actor0",
        "actor",
        [sys.executable, "-c", "import time; time.sleep(30)"],
        tmp_path / "actor0.log",
        threads=1,
        nice=role_nice("actor"),
    )
    child.start()
    try:
        assert child.popen is not None
        text = Path(f"/proc/{child.popen.pid}/autogroup").read_text()
        assert text.strip().endswith(f"nice {role_nice('actor')}"), text
    finally:
        child.signal(9)
        assert child.popen is not None
        child.popen.wait(timeout=10)
