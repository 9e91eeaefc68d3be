"""The messages of the wire: frozen, validated dataclasses (no torch, no `mvd` import).

The design in full: docs/design/protocol.messages.md.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np

from protocol.keys import check_name, check_role

SCHEMA_VERSION: Final = 2
"""2: chunks carry the actor's `incarnation`, progress the learner's `received` and
`checkpointed` stream positions (an actor resends what a restarted learner lacks)."""
MAX_SEQ: Final = 2**32 - 1
"""A chunk's `seq` fits in 32 bits: `stream_position` packs (incarnation, seq) into one int."""
MAX_INCARNATION: Final = 2**31 - 1
FRAME_CHANNELS: Final = 3
"""Transition frames are single RGB frames (stacks are rebuilt by the replay buffer)."""
MAX_TEXT_LEN: Final = 4096
MAX_CONFIG_LEN: Final = 64 * 1024
"""Characters of `RunInfo.config` (a resolved run config is about 2 KB of JSON)."""

_CAMERA_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
_TENSOR_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-/:]{0,255}")

TENSOR_DTYPES: Final = frozenset(
    [
        "float16",
        "float32",
        "float64",
        "int8",
        "int16",
        "int32",
        "int64",
        "uint8",
        "uint16",
        "uint32",
        "uint64",
        "bool",
    ]
)


def check_camera(name: object, what: str = "camera") -> str:
    """A camera name: an ASCII identifier of at most 64 chars ("first_person", "cam_a")."""
    if not isinstance(name, str) or not _CAMERA_RE.fullmatch(name):
        raise ValueError(f"{what} {name!r} is not a valid camera name ([A-Za-z_][A-Za-z0-9_]*)")
    return name


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


def _int(obj: object, name: str, lo: int | None = 0) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise ValueError(f"{name} must be an int, got {type(v).__name__} {v!r}")
    v = int(v)
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v}")
    if not -(2**63) <= v < 2**63:
        raise ValueError(f"{name} = {v} does not fit in 64 bits")
    _set(obj, name, v)


def _float(obj: object, name: str, lo: float | None = None, hi: float | None = None) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a float, got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ValueError(f"{name} = {v} is outside [{lo}, {hi}]")
    _set(obj, name, v)


def _bool(obj: object, name: str) -> None:
    v = getattr(obj, name)
    if not isinstance(v, bool | np.bool_):
        raise ValueError(f"{name} must be a bool, got {type(v).__name__} {v!r}")
    _set(obj, name, bool(v))


def _text(obj: object, name: str) -> None:
    v = getattr(obj, name)
    if not isinstance(v, str):
        raise ValueError(f"{name} must be a str, got {type(v).__name__} {v!r}")
    if len(v) > MAX_TEXT_LEN:
        raise ValueError(f"{name} is {len(v)} chars long (max {MAX_TEXT_LEN})")


def _array(
    name: str, a: object, dtype: str, ndim: int, shape: tuple[int | None, ...] = ()
) -> np.ndarray:
    """Check an array's type, dtype, rank and the dims given in `shape` (None: any)."""
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(a).__name__}")
    if a.dtype != np.dtype(dtype):
        raise ValueError(
            f"{name} must have dtype {dtype}, got {a.dtype} (use np.asarray(x, {dtype}))"
        )
    if a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {a.shape}")
    for i, want in enumerate(shape):
        if want is not None and a.shape[i] != want:
            raise ValueError(f"{name} has shape {a.shape}, dim {i} must be {want}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _str_int_map(obj: object, name: str) -> None:
    d = getattr(obj, name)
    if not isinstance(d, dict):
        raise ValueError(f"{name} must be a dict[str, int], got {type(d).__name__}")
    out = {}
    for k, v in d.items():
        check_name(k, f"{name} key")
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or int(v) < 0:
            raise ValueError(f"{name}[{k!r}] must be an int >= 0, got {v!r}")
        out[k] = int(v)
    _set(obj, name, out)


@dataclass(frozen=True, kw_only=True, slots=True)
class _Header:
    run_id: str
    sender: str
    """The sending process's id (an actor id, "learner", "eval-all", ...)."""
    seq: int
    schema_version: int = SCHEMA_VERSION

    def _check_header(self) -> None:
        check_name(self.run_id, "run_id")
        check_name(self.sender, "sender")
        _int(self, "seq")
        _int(self, "schema_version", lo=None)
        if self.schema_version != SCHEMA_VERSION:
            raise ValueError(f"schema_version {self.schema_version} != {SCHEMA_VERSION}")


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class TransitionChunk(_Header):
    """T >= 1 consecutive steps of one episode from one actor, frames sent once.

    frames[camera]: uint8 (K, 3, H, W), *single* new frames (not stacks), all cameras alike.
    If `first_step == 0` (the chunk opens the episode) K = T + 1: the reset observation, then the
    observation after each step; otherwise K = T (the observation before this chunk's first step
    ended the previous chunk). So the chunk that ends the episode carries the final observation
    (also on truncation) and no frame travels twice. `proprio` (K, P) is aligned with the frames.
    Only the last step may be terminated or truncated: a chunk never spans two episodes.
    """

    policy_version: int
    episode_id: int
    first_step: int
    """Index within the episode of this chunk's first action."""
    frames: dict[str, np.ndarray]
    actions: np.ndarray
    """float32 (T, A)."""
    rewards: np.ndarray
    """float32 (T,)."""
    terminated: np.ndarray
    """bool (T,): the MDP ended (no bootstrap)."""
    truncated: np.ndarray
    """bool (T,): time limit (bootstrap from the final observation)."""
    success: np.ndarray
    """bool (T,): info["is_success"] after each step."""
    proprio: np.ndarray | None = None
    """float32 (K, P) or None."""
    incarnation: int = 0
    """The actor process's restarts so far: its `seq` begins again at 1 with each."""

    @property
    def position(self) -> int:
        """`stream_position(incarnation, seq)`."""
        return stream_position(self.incarnation, self.seq)

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.frames)

    def head(self, steps: int) -> TransitionChunk:
        """The chunk's first `steps` steps with the frames and proprio that go with them (the
        same header): what a learner ingests of a chunk that crosses the run's budget."""
        if not 1 <= steps <= self.steps:
            raise ValueError(f"head({steps}) of a chunk of {self.steps} steps")
        k = steps + 1 if self.first_step == 0 else steps
        return replace(
            self,
            frames={cam: f[:k] for cam, f in self.frames.items()},
            actions=self.actions[:steps],
            rewards=self.rewards[:steps],
            terminated=self.terminated[:steps],
            truncated=self.truncated[:steps],
            success=self.success[:steps],
            proprio=None if self.proprio is None else self.proprio[:k],
        )

    def __post_init__(self) -> None:
        self._check_header()
        for name in ("policy_version", "episode_id", "first_step", "incarnation"):
            _int(self, name)
        if self.seq > MAX_SEQ or self.incarnation > MAX_INCARNATION:
            raise ValueError(
                f"seq {self.seq} or incarnation {self.incarnation} out of range "
                f"(seq <= {MAX_SEQ}, incarnation <= {MAX_INCARNATION})"
            )
        a = _array("actions", self.actions, "float32", 2)
        T = a.shape[0]
        if T < 1 or a.shape[1] < 1:
            raise ValueError(f"actions has shape {a.shape}; need T >= 1 steps and A >= 1")
        _array("rewards", self.rewards, "float32", 1, (T,))
        for name in ("terminated", "truncated", "success"):
            _array(name, getattr(self, name), "bool", 1, (T,))
        ended = self.terminated[:-1] | self.truncated[:-1]
        if ended.any():
            raise ValueError(
                f"step {int(np.argmax(ended))} of {T} ends the episode but is not the last step "
                "(a chunk never spans two episodes)"
            )
        K = T + 1 if self.first_step == 0 else T
        if not isinstance(self.frames, dict) or not self.frames:
            raise ValueError("frames must be a non-empty dict camera -> uint8 (K, 3, H, W)")
        first: tuple[int, ...] | None = None
        for cam, f in self.frames.items():
            check_camera(cam, "frames camera")
            _array(f"frames[{cam!r}]", f, "uint8", 4, (K, FRAME_CHANNELS))
            if first is None:
                first = f.shape
            elif f.shape != first:
                raise ValueError(f"frames[{cam!r}] has shape {f.shape}, other cameras {first}")
        if first is not None and (first[2] < 1 or first[3] < 1):
            raise ValueError(f"frames have an empty image shape {first}")
        if self.proprio is not None:
            p = _array("proprio", self.proprio, "float32", 2, (K,))
            if p.shape[1] < 1:
                raise ValueError(f"proprio has shape {p.shape}; P must be >= 1 (or None)")


def stream_position(incarnation: int, seq: int) -> int:
    """Where a chunk stands in its actor's stream, across restarts of the actor process:
    ``incarnation << 32 | seq``, ordered as (incarnation, seq); equal to `seq` for an actor's
    first incarnation. `Progress.received` and `Progress.checkpointed` hold such positions."""
    return (incarnation << 32) | seq


def split_position(position: int) -> tuple[int, int]:
    """(incarnation, seq) of a `stream_position`."""
    return position >> 32, position & MAX_SEQ


class ChecksumError(ValueError):
    """`Weights.checksum` does not match the tensors."""


def weights_checksum(tensors: dict[str, np.ndarray]) -> str:
    """blake2b-128 (hex) over each tensor's name, dtype, shape and little-endian bytes, in order.

    A changed value, name, dtype, shape or order changes it. ~45 ms for 37 MB on a Xeon core.
    It detects corruption and mix-ups, not forgery (anyone can recompute it): authenticate the
    link itself (Zenoh TLS / auth in a config file) where that matters.
    """
    h = hashlib.blake2b(digest_size=16)
    for name, t in tensors.items():
        le = t.astype(t.dtype.newbyteorder("<"), copy=False)
        h.update(f"{name}\0{le.dtype.name}\0{list(le.shape)}\0".encode())
        h.update(np.ascontiguousarray(le).reshape(-1).data.cast("B"))
    return h.hexdigest()


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class Weights(_Header):
    """The networks an actor needs (encoders + actor), as named raw tensors.

    `checksum` = `weights_checksum(tensors)`. Leave it "" when building: it is then computed;
    when given (as by `decode`) it is verified and a mismatch raises ValueError.
    """

    policy_version: int
    tensors: dict[str, np.ndarray]
    checksum: str = ""

    @property
    def nbytes(self) -> int:
        return sum(int(t.nbytes) for t in self.tensors.values())

    def __post_init__(self) -> None:
        self._check_header()
        _int(self, "policy_version")
        if not isinstance(self.tensors, dict):
            raise ValueError(f"tensors must be a dict, got {type(self.tensors).__name__}")
        for name, t in self.tensors.items():
            if not isinstance(name, str) or not _TENSOR_RE.fullmatch(name):
                raise ValueError(f"tensor name {name!r} is not valid ({_TENSOR_RE.pattern})")
            if not isinstance(t, np.ndarray):
                raise ValueError(f"tensors[{name!r}] must be a numpy array, got {type(t).__name__}")
            if t.dtype.name not in TENSOR_DTYPES:
                raise ValueError(
                    f"tensors[{name!r}] has dtype {t.dtype}; allowed: {sorted(TENSOR_DTYPES)}"
                )
        _text(self, "checksum")
        actual = weights_checksum(self.tensors)
        if not self.checksum:
            _set(self, "checksum", actual)
        elif self.checksum != actual:
            raise ChecksumError(f"weights checksum {self.checksum} != computed {actual}")


@dataclass(frozen=True, kw_only=True, slots=True)
class Progress(_Header):
    """The learner's state, published every second or so; actors read the rate limiter."""

    policy_version: int
    """The newest version the learner has published."""
    env_steps: int
    """Env steps ingested into replay, over all actors."""
    updates: int
    replay_size: int
    replay_bytes: int
    utd: float
    """Achieved updates per env step after init_steps."""
    policy_lag_min: int
    policy_lag_avg: float
    policy_lag_max: int
    ingest_steps_per_s: float
    updates_per_s: float
    learner_waiting: bool
    """The learner is ahead of the data and waiting for env steps."""
    learner_wait_s: float
    """Cumulative seconds spent waiting."""
    actors_should_pause: bool
    allowed_env_steps: int
    """Actors pause while total env steps > allowed_env_steps."""
    init_steps_done: bool
    drops: dict[str, int] = field(default_factory=dict)
    """Reason -> count of transitions dropped by the learner."""
    done: bool = False
    """The run reached its budget: everyone stops."""
    received: dict[str, int] = field(default_factory=dict)
    """Actor -> `stream_position` of the newest chunk this learner ingested from it."""
    checkpointed: dict[str, int] = field(default_factory=dict)
    """Actor -> `stream_position` of its newest chunk in this learner's newest checkpoint
    (written, or resumed from): the actor may forget its chunks up to there; a learner that
    restarts resumes from there, and the actor resends what came after."""

    def __post_init__(self) -> None:
        self._check_header()
        for name in (
            "policy_version",
            "env_steps",
            "updates",
            "replay_size",
            "replay_bytes",
            "policy_lag_min",
            "policy_lag_max",
            "allowed_env_steps",
        ):
            _int(self, name)
        for name in (
            "utd",
            "policy_lag_avg",
            "ingest_steps_per_s",
            "updates_per_s",
            "learner_wait_s",
        ):
            _float(self, name, lo=0.0)
        for name in ("learner_waiting", "actors_should_pause", "init_steps_done", "done"):
            _bool(self, name)
        for name in ("drops", "received", "checkpointed"):
            _str_int_map(self, name)


@dataclass(frozen=True, kw_only=True, slots=True)
class EvalResult(_Header):
    """One evaluation round of one camera set (`eval_episodes` deterministic episodes)."""

    policy_version: int
    env_step: int
    """Learner env steps when the evaluated weights were current."""
    camera_set: str
    """Key chunk naming the set: "all", "first_person", "first_person+third_person_side"."""
    cameras: tuple[str, ...]
    episodes: int
    mean_return: float
    std_return: float
    success_rate: float
    """Fraction of episodes successful at the final step (the paper's metric)."""
    any_success_rate: float
    """Fraction of episodes successful at any step."""
    fail_schedule: str = ""
    """Camera-failure schedule applied during the episodes ("" when none)."""
    wall_s: float = 0.0

    def __post_init__(self) -> None:
        self._check_header()
        for name in ("policy_version", "env_step", "episodes"):
            _int(self, name)
        check_name(self.camera_set, "camera_set")
        if not isinstance(self.cameras, tuple | list) or not self.cameras:
            raise ValueError(f"cameras must be a non-empty tuple of names, got {self.cameras!r}")
        _set(self, "cameras", tuple(check_camera(c) for c in self.cameras))
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras {self.cameras} name a camera twice")
        _float(self, "mean_return")
        _float(self, "std_return", lo=0.0)
        _float(self, "success_rate", 0.0, 1.0)
        _float(self, "any_success_rate", 0.0, 1.0)
        _float(self, "wall_s", lo=0.0)
        _text(self, "fail_schedule")


@dataclass(frozen=True, kw_only=True, slots=True)
class Heartbeat(_Header):
    """A process says it is alive and what it is doing (its `counters`: steps, drops, ...)."""

    role: str
    process_id: str
    pid: int
    status: str
    """"starting", "running", "paused", "stopping", ... (free text, short)."""
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._check_header()
        check_role(self.role)
        check_name(self.process_id, "process_id")
        _int(self, "pid")
        _text(self, "status")
        _str_int_map(self, "counters")


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class ActRequest(_Header):
    """One observation for a policy server: frames[camera] uint8 (C, H, W) (C = 3 * stack)."""

    frames: dict[str, np.ndarray]
    proprio: np.ndarray | None = None
    """float32 (P,) or None."""
    deterministic: bool = True

    def __post_init__(self) -> None:
        self._check_header()
        if not isinstance(self.frames, dict) or not self.frames:
            raise ValueError("frames must be a non-empty dict camera -> uint8 (C, H, W)")
        for cam, f in self.frames.items():
            check_camera(cam, "frames camera")
            _array(f"frames[{cam!r}]", f, "uint8", 3)
        if self.proprio is not None:
            _array("proprio", self.proprio, "float32", 1)
        _bool(self, "deterministic")


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class ActReply(_Header):
    """A policy server's answer: the action, or `error` != "" (then `action` is empty)."""

    action: np.ndarray
    """float32 (A,)."""
    policy_version: int
    cameras_used: tuple[str, ...] = ()
    error: str = ""

    def __post_init__(self) -> None:
        self._check_header()
        _array("action", self.action, "float32", 1)
        _int(self, "policy_version")
        if not isinstance(self.cameras_used, tuple | list):
            raise ValueError(f"cameras_used must be a tuple, got {self.cameras_used!r}")
        _set(self, "cameras_used", tuple(check_camera(c) for c in self.cameras_used))
        _text(self, "error")


@dataclass(frozen=True, kw_only=True, slots=True)
class RunInfo(_Header):
    """The run's resolved config, answered by its learner (queryable `mvd/<run>/config`), so
    that a command on a host without the run folder joins with the run's settings.

    `config` is the JSON object of the run's config.json (at most MAX_CONFIG_LEN characters;
    what a receiver keeps of it is its own business: `deploy.runs.join_config` drops the
    learner's network settings and paths). `code_version` is the learner's
    `mvd.golden.code_version()`: a joiner whose update math differs can say so.
    """

    config: str
    code_version: str

    def __post_init__(self) -> None:
        self._check_header()
        if not isinstance(self.config, str) or len(self.config) > MAX_CONFIG_LEN:
            raise ValueError(f"config must be a str of at most {MAX_CONFIG_LEN} characters")
        try:
            parsed = json.loads(self.config)
        except (ValueError, RecursionError) as e:
            raise ValueError(f"config is not JSON: {type(e).__name__}: {e}") from None
        if not isinstance(parsed, dict):
            raise ValueError(f"config must be a JSON object, got a {type(parsed).__name__}")
        _text(self, "code_version")
        if len(self.code_version) > 64:
            raise ValueError(f"code_version is {len(self.code_version)} characters, at most 64")

    def config_dict(self) -> dict[str, Any]:
        """The config as a dict (validated as a JSON object at construction)."""
        parsed: dict[str, Any] = json.loads(self.config)
        return parsed


Message = (
    TransitionChunk | Weights | Progress | EvalResult | Heartbeat | ActRequest | ActReply | RunInfo
)
MESSAGE_TYPES: Final[tuple[type[Any], ...]] = (
    TransitionChunk,
    Weights,
    Progress,
    EvalResult,
    Heartbeat,
    ActRequest,
    ActReply,
    RunInfo,
)
