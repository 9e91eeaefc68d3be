"""Which actor am I? `mvd-cluster actor --index auto` under an engine that starts N copies of
one command (Slurm steps, a Kubernetes StatefulSet, `docker compose --scale actor=N`).

The design in full: docs/design/deploy.placement.md.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Callable, Mapping

INDEX_ENVS = ("MVD_ACTOR_INDEX", "SLURM_PROCID", "JOB_COMPLETION_INDEX")
"""Environment variables that hold a 0-based copy number, in the order `auto` reads them."""

_ORDINAL = re.compile(r"^[a-z0-9]([a-z0-9-]*[a-z0-9])?-(\d+)$")
_COMPOSE = re.compile(r"^[a-z0-9][a-z0-9_.-]*[-_]actor[-_](\d+)(\..*)?$")


def _reverse_name() -> str | None:
    """This container's name by a reverse look-up of its address (None where it has none)."""
    try:
        address = socket.gethostbyname(socket.gethostname())
        return socket.gethostbyaddr(address)[0]
    except OSError:
        return None


def actor_index(
    text: str,
    env: Mapping[str, str] | None = None,
    hostname: str | None = None,
    reverse_name: Callable[[], str | None] = _reverse_name,
) -> int:
    """The actor index `text` means: an integer >= 0, or "auto" (the module docstring's rule).
    ValueError naming the field and what is allowed."""
    if text != "auto":
        try:
            index = int(text)
        except ValueError:
            index = -1
        if index < 0:
            raise ValueError(f"--index={text!r} is invalid: allowed an integer >= 0, or auto")
        return index
    env = os.environ if env is None else env
    for name in INDEX_ENVS:
        value = env.get(name)
        if value is not None and value != "":
            if not value.isdigit():
                raise ValueError(f"--index=auto: {name}={value!r} is not an integer >= 0")
            return int(value)
    host = (hostname if hostname is not None else socket.gethostname()).lower()
    m = _ORDINAL.match(host)  # a pod's host name is its name; a container's, its id
    if m is not None:
        return int(m.group(2))
    reverse = reverse_name()
    m = _COMPOSE.match(reverse.lower()) if reverse else None
    if m is not None and int(m.group(1)) >= 1:
        return int(m.group(1)) - 1
    raise ValueError(
        f"--index=auto found no copy number: none of {', '.join(INDEX_ENVS)} is set, and the "
        f"host name {host!r} is not NAME-K (a StatefulSet pod) and its address does not name a "
        "Compose container PROJECT-actor-K; give --index K"
    )
