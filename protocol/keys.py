"""Every Zenoh key expression of a run, built by the functions here (never by f-strings at call
sites), and `wiring()`: the one table of who publishes and who subscribes to what.

All keys live under `mvd/<run_id>/`. Run ids, actor ids, roles, process ids and camera-set
names are single key *chunks*: validated by `check_name`, which rejects the empty string,
whitespace, control and non-ASCII characters, the Zenoh specials `*`, `$`, `/`, `#`, `?`, and a
leading `@` (Zenoh's verbatim chunks, which wildcards never match). So `"all"` and
`"first_person+third_person_side"` are valid camera-set names, `"actor 1"` and `"a/b"` are not.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Literal

PREFIX = "mvd"
MAX_NAME_LEN = 128
_FORBIDDEN = frozenset("*$/#?")

Role = Literal["actor", "learner", "evaluator", "supervisor", "status", "policy_server", "client"]
ROLES: tuple[str, ...] = Role.__args__  # type: ignore[attr-defined]


def check_name(value: object, what: str = "name") -> str:
    """Return `value` if it is a valid single key chunk, else raise ValueError naming it."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {type(value).__name__} {value!r}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    if len(value) > MAX_NAME_LEN:
        raise ValueError(f"{what} {value[:40]!r}... is {len(value)} chars (max {MAX_NAME_LEN})")
    bad = sorted({c for c in value if c in _FORBIDDEN or not (c.isascii() and c.isprintable())})
    if bad or " " in value:
        shown = ", ".join(repr(c) for c in (bad or [" "]))
        raise ValueError(
            f"{what} {value!r} contains {shown}; key chunks exclude whitespace, "
            "non-ASCII and control characters and * $ / # ?"
        )
    if value.startswith("@"):
        raise ValueError(f"{what} {value!r} starts with '@' (a Zenoh verbatim chunk)")
    return value


def check_role(role: object) -> str:
    """A known process role (see `ROLES`)."""
    if role not in ROLES:
        raise ValueError(f"role {role!r} is not one of {', '.join(ROLES)}")
    return str(role)


def _key(run: str, *chunks: str) -> str:
    return "/".join((PREFIX, check_name(run, "run id"), *chunks))


def transitions_key(run: str, actor: str) -> str:
    """mvd/<run>/transitions/<actor>: one actor's `TransitionChunk`s."""
    return _key(run, "transitions", check_name(actor, "actor id"))


def transitions_all_key(run: str) -> str:
    """mvd/<run>/transitions/*: the learner's subscription to every actor."""
    return _key(run, "transitions", "*")


def weights_key(run: str) -> str:
    """mvd/<run>/weights: `Weights` broadcasts (every `weights_every` updates)."""
    return _key(run, "weights")


def latest_weights_key(run: str) -> str:
    """mvd/<run>/weights/latest: the learner's queryable serving the newest `Weights`."""
    return _key(run, "weights", "latest")


def config_key(run: str) -> str:
    """mvd/<run>/config: the learner's queryable serving the run's config (`RunInfo`)."""
    return _key(run, "config")


def progress_key(run: str) -> str:
    """mvd/<run>/progress: the learner's `Progress` (also the actors' rate limiter)."""
    return _key(run, "progress")


def eval_key(run: str, camera_set: str) -> str:
    """mvd/<run>/eval/<camera_set>: `EvalResult`s of one camera set ("all", "a+b", ...)."""
    return _key(run, "eval", check_name(camera_set, "camera set"))


def eval_all_key(run: str) -> str:
    """mvd/<run>/eval/*: every camera set's results."""
    return _key(run, "eval", "*")


def heartbeat_key(run: str, role: str, process_id: str) -> str:
    """mvd/<run>/heartbeat/<role>/<id>: one process's `Heartbeat`s."""
    return _key(run, "heartbeat", check_role(role), check_name(process_id, "process id"))


def heartbeat_all_key(run: str) -> str:
    """mvd/<run>/heartbeat/*/*: every process's heartbeats."""
    return _key(run, "heartbeat", "*", "*")


def alive_key(run: str, role: str, process_id: str) -> str:
    """mvd/<run>/alive/<role>/<id>: a process's liveliness token (gone when it dies)."""
    return _key(run, "alive", check_role(role), check_name(process_id, "process id"))


def alive_all_key(run: str) -> str:
    """mvd/<run>/alive/*/*: every liveliness token of the run."""
    return _key(run, "alive", "*", "*")


def parse_alive_key(key: str) -> tuple[str, str, str]:
    """(run, role, process id) of a key made by `alive_key`; ValueError otherwise."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != PREFIX or parts[2] != "alive":
        raise ValueError(f"{key!r} is not an alive key (mvd/<run>/alive/<role>/<id>)")
    run, role, pid = check_name(parts[1], "run id"), check_role(parts[3]), parts[4]
    return run, role, check_name(pid, "process id")


def fixed_by_key(key: str) -> dict[str, str]:
    """The message fields that a key of the run fixes, and their values: who may put on the key
    (access control, `protocol.access`) is who the message may say it is. transitions/<actor>:
    `sender`; heartbeat/<role>/<id>: `role`, `process_id` and `sender`; eval/<camera_set>:
    `camera_set`. Other keys fix none (weights and progress: `protocol.trust`)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != PREFIX:
        return {}
    kind = parts[2]
    if kind == "transitions" and len(parts) == 4:
        return {"sender": parts[3]}
    if kind == "heartbeat" and len(parts) == 5:
        return {"role": parts[3], "process_id": parts[4], "sender": parts[4]}
    if kind == "eval" and len(parts) == 4:
        return {"camera_set": parts[3]}
    return {}


def run_all_key(run: str) -> str:
    """mvd/<run>/**: everything of a run (serial mode's single bus, debugging taps)."""
    return _key(run, "**")


def policy_act_key(run: str) -> str:
    """mvd/<run>/policy/act: a policy server's queryable (`ActRequest` -> `ActReply`)."""
    return _key(run, "policy", "act")


@dataclass(frozen=True)
class Wire:
    """One edge of the process graph."""

    key: str
    """The key the publisher uses (`<actor_id>`-style placeholders where it varies)."""
    subscribe: str
    """The key expression the receivers declare."""
    kind: Literal["put", "queryable", "liveliness"]
    message: str
    """The `protocol.messages` class carried ("" for liveliness tokens)."""
    publishers: tuple[str, ...]
    subscribers: tuple[str, ...]
    congestion: Literal["block", "drop", "-"]
    """`block` where a lost message matters (Zenoh's DROP silently loses big fragmented ones)."""


def wiring(run: str) -> tuple[Wire, ...]:
    """Every key of run `run`: who publishes it, who subscribes, with which message."""
    a, r, p = "<actor_id>", "<role>", "<id>"
    t_key, hb_key = _key(run, "transitions", a), _key(run, "heartbeat", r, p)
    live_key, set_key = _key(run, "alive", r, p), _key(run, "eval", "<camera_set>")
    every = ("actor", "learner", "evaluator", "supervisor", "policy_server")
    watchers = ("supervisor", "status")
    return (
        # Actors stream new frames + actions to the learner's replay; loss would leave holes.
        Wire(
            t_key,
            transitions_all_key(run),
            "put",
            "TransitionChunk",
            ("actor",),
            ("learner",),
            "block",
        ),
        # The learner broadcasts encoders + actor every `weights_every` updates (20.5 MB Panda MVD).
        Wire(
            weights_key(run),
            weights_key(run),
            "put",
            "Weights",
            ("learner",),
            ("actor", "evaluator", "policy_server"),
            "block",
        ),
        # Late joiners `get` the newest weights instead of waiting for the next broadcast.
        Wire(
            latest_weights_key(run),
            latest_weights_key(run),
            "queryable",
            "Weights",
            ("learner",),
            ("actor", "evaluator", "policy_server"),
            "block",
        ),
        # Commands joining from a host without the run folder ask the learner for the config.
        Wire(
            config_key(run),
            config_key(run),
            "queryable",
            "RunInfo",
            ("learner",),
            ("evaluator", "status", "policy_server"),
            "block",
        ),
        # Counters + the rate limiter: actors pause while env steps > allowed_env_steps. Block:
        # the pause and the final `done` must arrive (a few hundred bytes every 0.5 s).
        Wire(
            progress_key(run),
            progress_key(run),
            "put",
            "Progress",
            ("learner",),
            ("actor", "evaluator", *watchers),
            "block",
        ),
        # Evaluators report return and success per camera set; the learner logs them.
        Wire(
            set_key,
            eval_all_key(run),
            "put",
            "EvalResult",
            ("evaluator",),
            ("learner", *watchers),
            "block",
        ),
        # Every process says what it is doing; only the latest matters.
        Wire(hb_key, heartbeat_all_key(run), "put", "Heartbeat", every, watchers, "drop"),
        # Liveliness: the token vanishes within ms of a crash (lease for a frozen process).
        # Actors watch the learner's: they hold their chunks while it is gone. The learner
        # watches the actors' and evaluators': past its budget it stays up until they have gone.
        Wire(
            live_key,
            alive_all_key(run),
            "liveliness",
            "",
            every,
            (*watchers, "actor", "learner"),
            "-",
        ),
        # A policy server answers single observations with actions (for rollouts elsewhere).
        Wire(
            policy_act_key(run),
            policy_act_key(run),
            "queryable",
            "ActRequest/ActReply",
            ("policy_server",),
            ("client",),
            "block",
        ),
    )


def check_key_expr(expr: object) -> str:
    """A key or key expression: "/"-separated chunks, each a valid name, `*` or `**`."""
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"key expression must be a non-empty str, got {expr!r}")
    for chunk in expr.split("/"):
        if chunk not in ("*", "**"):
            check_name(chunk, f"chunk {chunk!r} of key expression {expr!r}")
    return expr


def key_intersects(a: str, b: str) -> bool:
    """Whether key expressions `a` and `b` share a key (Zenoh's `*`: one chunk, `**`: any number).

    With a concrete key as `b` this is "subscription `a` receives a put on `b`".
    """
    x, y = a.split("/"), b.split("/")

    @functools.cache
    def match(i: int, j: int) -> bool:
        if i == len(x) and j == len(y):
            return True
        if i < len(x) and x[i] == "**":
            return match(i + 1, j) or (j < len(y) and match(i, j + 1))
        if j < len(y) and y[j] == "**":
            return match(i, j + 1) or (i < len(x) and match(i + 1, j))
        if i == len(x) or j == len(y):
            return False
        return (x[i] == y[j] or x[i] == "*" or y[j] == "*") and match(i + 1, j + 1)

    return match(0, 0)


_PLACEHOLDER = re.compile(r"<[a-z_]+>")


@functools.lru_cache(maxsize=4096)
def wire_for(key: str) -> Wire | None:
    """The `wiring()` row a concrete key is put or queried on (None: not a key of a run, or a
    liveliness token). What a publisher declares is taken from here (`congestion_for`)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        return None
    for w in wiring(parts[1]):
        if w.kind != "liveliness" and key_intersects(_PLACEHOLDER.sub("*", w.key), key):
            return w
    return None


def congestion_for(key: str) -> Literal["block", "drop"]:
    """The congestion control of a put on `key`: its wiring row's ("block" for keys outside
    the wiring, e.g. a benchmark's own)."""
    w = wire_for(key)
    return "drop" if w is not None and w.congestion == "drop" else "block"
