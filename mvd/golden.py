"""The learner's golden checksums: the math of the update, pinned to stored numbers.

`compute_checksums()` runs a few updates of the production configurations (84 px paper
networks; SAC-AE+MVD and DrQ+MVD; fp32 and bf16/channels_last) from a fixed seed on a fixed
batch and hashes the parameters; `golden.json` beside this file holds the expected values. A
change to the math changes them: `tests/test_golden.py` fails and says how to update the file
on purpose (`python -m mvd.golden --write`).

`code_version()` is the short hash of the stored file: the version of the update's math that a
learning study records with every slice (and refuses to resume across).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

GOLDEN_PATH = Path(__file__).with_name("golden.json")


def stored_checksums() -> dict[str, str]:
    """The checksums stored in the repo: configuration name -> hex digest."""
    data = json.loads(GOLDEN_PATH.read_text())
    return {str(k): str(v) for k, v in data["checksums"].items()}


def code_version() -> str:
    """A 12-hex-digit version of the update's math: the hash of the stored checksums."""
    blob = json.dumps(stored_checksums(), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]
