"""Bytes <-> messages: a 4-byte header (b"MVD" + type tag) then one msgpack map. Never pickle.

The design in full: docs/design/protocol.codec.md.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, fields
from typing import Any, Final, Literal, TypeVar, overload

import lz4.frame
import msgpack
import numpy as np
import zstandard

from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    TENSOR_DTYPES,
    ActReply,
    ActRequest,
    ChecksumError,
    EvalResult,
    Heartbeat,
    Message,
    Progress,
    RunInfo,
    TransitionChunk,
    Weights,
    check_camera,
)

Codec = Literal["zstd", "lz4", "none"]
CODECS: Final = ("zstd", "lz4", "none")
ZSTD_LEVEL: Final = 1
MAGIC: Final = b"MVD"
HEADER_LEN: Final = 4
MAX_DIMS: Final = 8
MiB: Final = 1 << 20

Reason = Literal[
    "malformed",
    "oversized",
    "foreign_run",
    "old_schema",
    "bad_checksum",
    "unknown_camera",
    "wrong_type",
]


class DecodeError(ValueError):
    """A payload that is not a valid message. `reason` is a counter name (see `Reason`)."""

    def __init__(self, reason: Reason, message: str, field: str = "") -> None:
        super().__init__(f"{reason}: {field + ': ' if field else ''}{message}")
        self.reason: Reason = reason
        self.field = field


@dataclass(frozen=True)
class Limits:
    """What a receiver accepts; everything bigger is rejected before it is allocated."""

    max_payload_bytes: int = 256 * MiB
    max_frame_bytes: int = 64 * MiB
    """Decoded bytes of one camera's frame array (also bounds every small array)."""
    max_tensor_bytes: int = 256 * MiB
    max_tensors: int = 4096
    max_decoded_bytes: int = 1024 * MiB
    """Decoded bytes of all arrays of one message together."""
    max_steps: int = 10_000
    """Steps (T) of one chunk."""
    max_cameras: int = 16
    cameras: frozenset[str] | None = None
    """Allowed camera names; None: any valid camera name."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "cameras" and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"Limits.{f.name} must be an int >= 1, got {v!r}")
        if self.cameras is not None:
            object.__setattr__(self, "cameras", frozenset(check_camera(c) for c in self.cameras))


DEFAULT_LIMITS: Final = Limits()

# Wire schema of each message: its type tag and each field's kind. The map holds exactly these.
_HEADER_FIELDS: Final = {"schema_version": "int", "run_id": "str", "sender": "str", "seq": "int"}
_SCHEMAS: Final[dict[type[Any], tuple[int, dict[str, str]]]] = {
    TransitionChunk: (
        1,
        {
            "policy_version": "int",
            "episode_id": "int",
            "first_step": "int",
            "frames": "frames",
            "actions": "array",
            "rewards": "array",
            "terminated": "array",
            "truncated": "array",
            "success": "array",
            "proprio": "opt_array",
            "incarnation": "int",
        },
    ),
    Weights: (2, {"policy_version": "int", "tensors": "tensors", "checksum": "str"}),
    Progress: (
        3,
        {
            "policy_version": "int",
            "env_steps": "int",
            "updates": "int",
            "replay_size": "int",
            "replay_bytes": "int",
            "utd": "float",
            "policy_lag_min": "int",
            "policy_lag_avg": "float",
            "policy_lag_max": "int",
            "ingest_steps_per_s": "float",
            "updates_per_s": "float",
            "learner_waiting": "bool",
            "learner_wait_s": "float",
            "actors_should_pause": "bool",
            "allowed_env_steps": "int",
            "init_steps_done": "bool",
            "drops": "int_map",
            "done": "bool",
            "received": "int_map",
            "checkpointed": "int_map",
        },
    ),
    EvalResult: (
        4,
        {
            "policy_version": "int",
            "env_step": "int",
            "camera_set": "str",
            "cameras": "cameras",
            "episodes": "int",
            "mean_return": "float",
            "std_return": "float",
            "success_rate": "float",
            "any_success_rate": "float",
            "fail_schedule": "str",
            "wall_s": "float",
        },
    ),
    Heartbeat: (
        5,
        {
            "role": "str",
            "process_id": "str",
            "pid": "int",
            "status": "str",
            "counters": "int_map",
        },
    ),
    ActRequest: (6, {"frames": "frames", "proprio": "opt_array", "deterministic": "bool"}),
    ActReply: (
        7,
        {
            "action": "array",
            "policy_version": "int",
            "cameras_used": "cameras",
            "error": "str",
        },
    ),
    RunInfo: (8, {"config": "str", "code_version": "str"}),
}
_FIELDS: Final = {t: {**_HEADER_FIELDS, **s} for t, (_, s) in _SCHEMAS.items()}
_BY_TAG: Final = {tag: t for t, (tag, _) in _SCHEMAS.items()}
_TAG: Final = {t: bytes([tag]) for t, (tag, _) in _SCHEMAS.items()}
_ARRAY_KEYS: Final = frozenset(["dtype", "shape", "codec", "data"])
_DTYPES: Final = {name: np.dtype(name).newbyteorder("<") for name in TENSOR_DTYPES}
_NAMES: Final = {dtype: name for name, dtype in _DTYPES.items()}
assert set(_SCHEMAS) == set(MESSAGE_TYPES)

_local = threading.local()  # zstd contexts are not thread-safe: one pair per thread


def _cctx() -> zstandard.ZstdCompressor:
    c = getattr(_local, "cctx", None)
    if c is None:
        c = _local.cctx = zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_content_size=True)
    return c


def _dctx() -> zstandard.ZstdDecompressor:
    d = getattr(_local, "dctx", None)
    if d is None:
        d = _local.dctx = zstandard.ZstdDecompressor()
    return d


# ---------------------------------------------------------------------------------------------
# encode


def _encode_array(a: np.ndarray, codec: str) -> dict[str, Any]:
    le = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    raw = le.reshape(-1).data.cast("B")
    data: Any
    if codec == "none":
        data = raw
    elif codec == "zstd":
        data = _cctx().compress(raw)
    else:
        data = lz4.frame.compress(raw, store_size=True)
    name = _NAMES.get(le.dtype) or le.dtype.name  # .name is slow-ish: a dict lookup first
    return {"dtype": name, "shape": list(a.shape), "codec": codec, "data": data}


def encode(message: Message, *, codec: Codec = "zstd") -> bytes:
    """The wire bytes of `message`; `codec` compresses image frames (other arrays go raw)."""
    schema = _SCHEMAS.get(type(message))
    if schema is None:
        raise TypeError(f"cannot encode {type(message).__name__}: not a protocol message")
    if codec not in CODECS:
        raise ValueError(f"codec {codec!r} is not one of {', '.join(CODECS)}")
    out: dict[str, Any] = {}
    for name, kind in _FIELDS[type(message)].items():
        v = getattr(message, name)
        if kind == "frames":
            v = {cam: _encode_array(f, codec) for cam, f in v.items()}
        elif kind == "tensors":
            v = {k: _encode_array(t, "none") for k, t in v.items()}
        elif kind == "array" or (kind == "opt_array" and v is not None):
            v = _encode_array(v, "none")
        elif kind == "cameras":
            v = list(v)
        out[name] = v
    return MAGIC + _TAG[type(message)] + msgpack.packb(out, use_bin_type=True)


# ---------------------------------------------------------------------------------------------
# decode


class _Budget:
    """Decoded bytes left for the message being decoded, and its cap on a first dim (steps)."""

    def __init__(self, n: int, max_len0: int | None) -> None:
        self.left = n
        self.max_len0 = max_len0

    def take(self, n: int, field: str) -> None:
        if n > self.left:
            raise DecodeError(
                "oversized", f"arrays exceed max_decoded_bytes by {n - self.left}", field
            )
        self.left -= n


def _decompress(codec: str, data: bytes, nbytes: int, field: str) -> bytes:
    if codec == "none":
        if len(data) != nbytes:
            raise DecodeError(
                "malformed", f"{len(data)} data bytes, dtype and shape say {nbytes}", field
            )
        return data
    if codec == "zstd":
        try:
            size = zstandard.frame_content_size(data)
        except zstandard.ZstdError as e:
            raise DecodeError("malformed", f"bad zstd frame header: {e}", field) from None
        if size != nbytes:  # zstd allocates what the header says, whatever max_output_size says
            raise DecodeError(
                "malformed", f"zstd frame declares {size} bytes, expected {nbytes}", field
            )
        out = _dctx().decompress(data, max_output_size=nbytes)
    elif codec == "lz4":
        info = lz4.frame.get_frame_info(data)
        if info["content_size"] != nbytes:  # 0 when not stored: only valid for empty arrays
            raise DecodeError(
                "malformed",
                f"lz4 frame declares {info['content_size']} bytes, expected {nbytes}",
                field,
            )
        d = lz4.frame.LZ4FrameDecompressor()
        out = d.decompress(data, max_length=nbytes)
        if not d.eof:
            raise DecodeError("malformed", "lz4 frame is longer than its declared size", field)
    else:
        raise DecodeError("malformed", f"unknown codec {codec!r}", field)
    if len(out) != nbytes:
        raise DecodeError("malformed", f"decompressed {len(out)} bytes, expected {nbytes}", field)
    return out


def _decode_array(obj: object, field: str, max_bytes: int, budget: _Budget) -> np.ndarray:
    if not isinstance(obj, dict) or obj.keys() != _ARRAY_KEYS:
        got = sorted(map(str, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise DecodeError(
            "malformed", f"an array must be a map of {sorted(_ARRAY_KEYS)}, got {got}", field
        )
    dtype_name, shape, codec, data = obj["dtype"], obj["shape"], obj["codec"], obj["data"]
    if not isinstance(dtype_name, str) or dtype_name not in _DTYPES:
        raise DecodeError("malformed", f"dtype {dtype_name!r} not in {sorted(_DTYPES)}", field)
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_DIMS
        or not all(type(d) is int and 0 <= d < 2**40 for d in shape)
    ):
        raise DecodeError(
            "malformed", f"shape {shape!r} is not a list of <= {MAX_DIMS} dims >= 0", field
        )
    if not isinstance(codec, str) or not isinstance(data, bytes):
        raise DecodeError("malformed", "codec must be a str and data bytes", field)
    dtype = _DTYPES[dtype_name]
    nbytes = dtype.itemsize
    for d in shape:
        nbytes *= d
    if nbytes > max_bytes:
        raise DecodeError(
            "oversized", f"shape {shape} of {dtype_name} is {nbytes} B > {max_bytes}", field
        )
    if budget.max_len0 is not None and shape and shape[0] > budget.max_len0:
        raise DecodeError("oversized", f"{shape[0]} rows > max_steps + 1", field)
    budget.take(nbytes, field)
    try:
        raw = _decompress(codec, data, nbytes, field)
    except (zstandard.ZstdError, RuntimeError, ValueError) as e:  # lz4 raises RuntimeError
        if isinstance(e, DecodeError):
            raise
        raise DecodeError("malformed", f"{codec} data: {type(e).__name__}: {e}", field) from None
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def _check_camera(name: object, limits: Limits, field: str) -> str:
    try:
        check_camera(name)
    except ValueError as e:
        raise DecodeError("malformed", str(e), field) from None
    assert isinstance(name, str)
    if limits.cameras is not None and name not in limits.cameras:
        raise DecodeError(
            "unknown_camera", f"camera {name!r} not in {sorted(limits.cameras)}", field
        )
    return name


def _decode_field(kind: str, v: object, name: str, limits: Limits, budget: _Budget) -> Any:
    # Strict wire types: bool is not an int, an int is not a float.
    if kind == "int":
        ok = type(v) is int
    elif kind == "float":
        ok = type(v) is float
    elif kind == "bool":
        ok = type(v) is bool
    elif kind == "str":
        ok = type(v) is str
    elif kind == "array" or kind == "opt_array":
        if v is None and kind == "opt_array":
            return None
        return _decode_array(v, name, limits.max_frame_bytes, budget)
    elif kind == "frames":
        if not isinstance(v, dict) or not 1 <= len(v) <= limits.max_cameras:
            raise DecodeError("malformed", f"need a map of 1..{limits.max_cameras} cameras", name)
        out = {}
        for cam, a in v.items():
            f = f"{name}[{cam!r}]"
            out[_check_camera(cam, limits, f)] = _decode_array(a, f, limits.max_frame_bytes, budget)
        return out
    elif kind == "tensors":
        if not isinstance(v, dict) or len(v) > limits.max_tensors:
            raise DecodeError(
                "malformed", f"need a map of at most {limits.max_tensors} tensors", name
            )
        return {
            k: _decode_array(t, f"{name}[{k!r}]", limits.max_tensor_bytes, budget)
            for k, t in v.items()
        }
    elif kind == "cameras":
        if not isinstance(v, list) or len(v) > limits.max_cameras:
            raise DecodeError(
                "malformed", f"need a list of at most {limits.max_cameras} names", name
            )
        return tuple(_check_camera(c, limits, name) for c in v)
    elif kind == "int_map":
        ok = isinstance(v, dict) and all(type(x) is int for x in v.values())
    else:  # pragma: no cover - a schema typo
        raise AssertionError(kind)
    if not ok:
        raise DecodeError("malformed", f"expected {kind}, got {type(v).__name__} {_short(v)}", name)
    return v


def _short(v: object) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _decode(
    payload: object,
    limits: Limits,
    expected_run: str | None,
    expect: type[Any] | tuple[type[Any], ...] | None,
) -> Message:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError("malformed", f"payload must be bytes, got {type(payload).__name__}")
    view = memoryview(payload).cast("B")
    if view.nbytes > limits.max_payload_bytes:
        raise DecodeError(
            "oversized", f"{view.nbytes} B > max_payload_bytes {limits.max_payload_bytes}"
        )
    if view.nbytes < HEADER_LEN or view[:3] != MAGIC:
        raise DecodeError("malformed", f"no {MAGIC!r} header: {bytes(view[:8])!r}")
    cls = _BY_TAG.get(view[3])
    if cls is None:
        raise DecodeError("malformed", f"unknown message type tag {view[3]}")
    if expect is not None and not issubclass(cls, expect):
        wanted = " or ".join(
            c.__name__ for c in (expect if isinstance(expect, tuple) else [expect])
        )
        raise DecodeError("wrong_type", f"got a {cls.__name__} where a {wanted} was expected")
    try:
        obj = msgpack.unpackb(
            view[HEADER_LEN:],
            raw=False,
            strict_map_key=True,
            max_bin_len=limits.max_payload_bytes,
            max_str_len=1 * MiB,
            max_array_len=max(limits.max_cameras, 64),
            max_map_len=max(limits.max_tensors, 1024),
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises ValueError, StackError, ExtraData, UnicodeError...
        big = "exceeds max" in str(e) and "ext_len" not in str(e)  # ext types: never valid
        reason: Reason = "oversized" if big else "malformed"
        raise DecodeError(reason, f"not a valid msgpack body ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise DecodeError("malformed", f"body is a {type(obj).__name__}, not a map")
    version = obj.get("schema_version")
    if type(version) is not int:
        raise DecodeError("malformed", f"missing or non-int schema_version {_short(version)}")
    if version != SCHEMA_VERSION:
        raise DecodeError(
            "old_schema", f"schema_version {version}, this build speaks {SCHEMA_VERSION}"
        )
    run = obj.get("run_id")
    if expected_run is not None and run != expected_run:  # cheap: before any decompression
        raise DecodeError("foreign_run", f"run_id {_short(run)} != {expected_run!r}", "run_id")
    schema = _FIELDS[cls]
    if obj.keys() != schema.keys():
        missing, extra = (
            sorted(schema.keys() - obj.keys()),
            sorted(map(str, obj.keys() - schema.keys())),
        )
        raise DecodeError("malformed", f"{cls.__name__} fields: missing {missing}, extra {extra}")
    # a chunk's arrays all have T or T + 1 rows: bounded before anything is decompressed
    steps_cap = limits.max_steps + 1 if cls is TransitionChunk else None
    budget = _Budget(limits.max_decoded_bytes, steps_cap)
    kwargs = {
        name: _decode_field(kind, obj[name], name, limits, budget) for name, kind in schema.items()
    }
    if (
        cls is TransitionChunk
        and kwargs["actions"].ndim >= 1
        and kwargs["actions"].shape[0] > limits.max_steps
    ):
        raise DecodeError("oversized", f"{kwargs['actions'].shape[0]} steps > max_steps", "actions")
    try:
        return cls(**kwargs)
    except ChecksumError as e:
        raise DecodeError("bad_checksum", str(e), "checksum") from None
    except (ValueError, TypeError) as e:
        raise DecodeError("malformed", str(e)) from None


_M = TypeVar("_M")


@overload
def decode(
    payload: bytes,
    *,
    limits: Limits | None = None,
    expected_run: str | None = None,
    expect: type[_M],
) -> _M: ...


@overload
def decode(
    payload: bytes,
    *,
    limits: Limits | None = None,
    expected_run: str | None = None,
    expect: tuple[type[Any], ...] | None = None,
) -> Message: ...


def decode(
    payload: bytes,
    *,
    limits: Limits | None = None,
    expected_run: str | None = None,
    expect: type[Any] | tuple[type[Any], ...] | None = None,
) -> Any:
    """The message in `payload`, validated; `DecodeError` for anything else, never another error.

    expected_run: reject other runs' messages ("foreign_run") before decompressing anything.
    expect: the accepted message class(es); another type is a "wrong_type" DecodeError. One
    class types the result as that class.
    """
    try:
        return _decode(payload, limits or DEFAULT_LIMITS, expected_run, expect)
    except DecodeError:
        raise
    except Exception as e:  # zstd/lz4/numpy errors, MemoryError, a bug: never let one escape
        raise DecodeError("malformed", f"{type(e).__name__}: {e}") from None


def message_type(payload: bytes) -> type[Any] | None:
    """The message class named by `payload`'s header, or None (no decoding, no validation)."""
    if len(payload) < HEADER_LEN or payload[:3] != MAGIC:
        return None
    return _BY_TAG.get(payload[3])
