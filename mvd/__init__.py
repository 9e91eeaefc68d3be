"""mvd: the library (no networking).

`from mvd import Policy` gives `mvd.agents.Policy`, imported on first use, so that
`import mvd.config` does not load torch; `mvd.export.load(folder)` reads an exported policy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mvd.agents.policy import Policy


def __getattr__(name: str) -> Any:
    if name == "Policy":
        from mvd.agents.policy import Policy

        return Policy
    raise AttributeError(f"module 'mvd' has no attribute {name!r}")


__all__ = ["Policy"]
