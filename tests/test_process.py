"""How every process of the system ends (runtime.process): without the shutdown's garbage
collections, its other exit handlers still run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENTRY_POINTS = {
    # the mvd-cluster script (a command that runs to its end)
    "mvd-cluster": "sys.argv = ['mvd-cluster', 'presets']\nfrom deploy.cli import main\nmain()\n",
    # python -m deploy.roles (what `up` spawns; --help: it exits through SystemExit)
    "deploy.roles": "import runpy\nsys.argv = ['deploy.roles', '--help']\n"
    "runpy.run_module('deploy.roles', run_name='__main__')\n",
}


@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_an_entry_point_exits_without_the_final_collections(entry: str) -> None:
    code = (
        "import atexit, gc, sys\n"
        # registered first, so it runs last: after the entry point's freeze
        "atexit.register(lambda: print('frozen:', gc.get_freeze_count() > 0, flush=True))\n"
        + ENTRY_POINTS[entry]
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert out.returncode == 0, out.stderr
    assert "smoke" in out.stdout or "usage" in out.stdout  # the command ran
    assert out.stdout.rstrip().endswith("frozen: True"), out.stdout[-300:]


def test_without_the_call_nothing_is_frozen() -> None:
    code = (
        "import atexit, gc\natexit.register(lambda: print('frozen:', gc.get_freeze_count() > 0))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "frozen: False"  # the check above can fail
