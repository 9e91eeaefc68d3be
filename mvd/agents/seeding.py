"""Independent seeds for the agent's generators, derived from one run seed."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Seeds(NamedTuple):
    init: int
    """Weight initialisation (identical in `Agent` and `Policy` for the same seed)."""
    update: int
    act: int


def derive_seeds(seed: int) -> Seeds:
    """Three 63-bit seeds from `seed` via numpy's SeedSequence (no collisions across seeds)."""
    words = np.random.SeedSequence(seed).generate_state(3, dtype=np.uint64)
    return Seeds(*(int(w) >> 1 for w in words))


__all__ = ["Seeds", "derive_seeds"]
