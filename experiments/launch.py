"""How a study or a sweep starts one of its runs: `mvd-cluster up ...` (or `serial`) as a
subprocess whose output goes to the run's log, told not to print its own cost (the study or
sweep said the cost of all its runs), in a session of its own when the caller decides about
Ctrl-C itself (a study: it stops its runs with SIGINT at the end of a slice)."""

from __future__ import annotations

import os
import subprocess
from typing import IO

from deploy.cost import NO_ESTIMATE_ENV


def spawn_run(cmd: list[str], log: IO[bytes], *, own_session: bool) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", NO_ESTIMATE_ENV: "1"}
    return subprocess.Popen(
        cmd,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=own_session,
    )
