"""Niced sessions: a child in its own session is niced against other sessions too (autogroup)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from deploy.supervisor import nice_session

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
