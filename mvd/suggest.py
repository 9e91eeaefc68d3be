"""'Did you mean ...?' for a mistyped name (a preset, a config field, a camera, a task)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def did_you_mean(words: Iterable[str], choices: Iterable[str]) -> str:
    """' (did you mean X?)' naming the closest choice of each word that has one ('' when none),
    to put after the mistyped name in an error message."""
    options = list(choices)
    found: list[str] = []
    for word in words:
        close = difflib.get_close_matches(word, options, n=1, cutoff=0.6)
        if close and close[0] not in found:
            found.append(close[0])
    return f" (did you mean {' or '.join(repr(f) for f in found)}?)" if found else ""
