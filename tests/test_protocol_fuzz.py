"""Property-based and mutation fuzzing of `decode`: it returns a valid message or raises
DecodeError, for any input, quickly. Nothing else may escape."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from protocol_helpers import all_messages

from protocol import CODECS, DecodeError, Limits, decode, encode
from protocol.codec import MAGIC
from protocol.messages import MESSAGE_TYPES

pytestmark = pytest.mark.timeout(120)
FUZZ = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)
VALID = [encode(m, codec=c) for m in all_messages("fuzz") for c in CODECS]
SMALL = Limits(max_payload_bytes=8 << 20, max_decoded_bytes=16 << 20)


def check(payload: bytes, limits: Limits | None = SMALL) -> None:
    t0 = time.perf_counter()
    try:
        msg = decode(payload, limits=limits)
    except DecodeError as e:
        assert e.reason
    else:
        assert isinstance(msg, MESSAGE_TYPES)
    assert time.perf_counter() - t0 < 1.0


@FUZZ
@given(st.binary(max_size=4096))
def test_random_bytes(data: bytes) -> None:
    check(data)


@FUZZ
@given(st.integers(1, 7), st.binary(max_size=4096))
def test_random_body_after_a_valid_header(tag: int, data: bytes) -> None:
    check(MAGIC + bytes([tag]) + data)


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_truncated(payload: bytes, data: st.DataObject) -> None:
    n = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(DecodeError):
        decode(payload[:n])


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_bit_flips(payload: bytes, data: st.DataObject) -> None:
    b = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] ^= 1 << data.draw(st.integers(0, 7))
    check(bytes(b))


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_byte_splices(payload: bytes, data: st.DataObject) -> None:
    """Overwrite, insert or delete a run of bytes somewhere in a valid message."""
    i = data.draw(st.integers(0, len(payload)))
    junk = data.draw(st.binary(min_size=1, max_size=16))
    op = data.draw(st.sampled_from(["overwrite", "insert", "delete"]))
    if op == "overwrite":
        out = payload[:i] + junk + payload[i + len(junk) :]
    elif op == "insert":
        out = payload[:i] + junk + payload[i:]
    else:
        out = payload[:i] + payload[i + len(junk) :]
    check(out)


scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True),
    st.text(max_size=20),
    st.binary(max_size=64),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=20,
)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path into the nested maps/lists of a message body."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _replace(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: _replace(obj[head], rest, value)}
    return [_replace(v, rest, value) if i == head else v for i, v in enumerate(obj)]


BODIES = [(p[:4], msgpack.unpackb(p[4:], raw=False)) for p in VALID]


@settings(FUZZ, max_examples=600)
@given(st.sampled_from(BODIES), st.data(), values)
def test_structural_mutations(header_body: tuple[bytes, Any], data: st.DataObject, v: Any) -> None:
    """Replace any field, sub-field, dim, dtype, codec or data with any msgpack value."""
    header, obj = header_body
    path = data.draw(st.sampled_from(_paths(obj)[1:]))
    check(header + msgpack.packb(_replace(obj, path, v), use_bin_type=True))


@settings(FUZZ, max_examples=200)
@given(st.sampled_from(BODIES), st.data())
def test_dropped_or_added_keys(header_body: tuple[bytes, Any], data: st.DataObject) -> None:
    header, obj = header_body
    path = data.draw(st.sampled_from([p for p in _paths(obj)[1:] if p]))
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict):
        if data.draw(st.booleans()):
            parent = {k: v for k, v in parent.items() if k != path[-1]}
        else:
            parent = {**parent, data.draw(st.text(max_size=6)): 1}
        check(header + msgpack.packb(_replace(obj, path[:-1], parent), use_bin_type=True))


@FUZZ
@given(st.sampled_from(BODIES), st.lists(st.integers(-5, 2**40), min_size=0, max_size=9))
def test_random_shapes(header_body: tuple[bytes, Any], shape: list[int]) -> None:
    header, obj = header_body
    for path in _paths(obj):
        if path and path[-1] == "shape":
            check(header + msgpack.packb(_replace(obj, path, shape), use_bin_type=True))
