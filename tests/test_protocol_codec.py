"""encode/decode: round trips, validation, strict types, limits, zip bombs, speed."""

from __future__ import annotations

import io
import resource
import time
from typing import Any

import lz4.frame
import msgpack
import numpy as np
import pytest
import zstandard
from protocol_helpers import CAMERAS, all_messages, make_chunk, make_weights, messages_equal

from protocol import (
    CODECS,
    DecodeError,
    Limits,
    RunInfo,
    TransitionChunk,
    Weights,
    decode,
    encode,
    message_type,
)
from protocol.codec import _FIELDS, MAGIC
from protocol.messages import SCHEMA_VERSION

pytestmark = pytest.mark.timeout(60)
RUN = "test-run"


def body(payload: bytes) -> dict[str, Any]:
    out: dict[str, Any] = msgpack.unpackb(payload[4:], raw=False)
    return out


def repack(payload: bytes, obj: object) -> bytes:
    return payload[:4] + msgpack.packb(obj, use_bin_type=True)


def reason(payload: bytes, **kw: Any) -> str:
    with pytest.raises(DecodeError) as e:
        decode(payload, **kw)
    return e.value.reason


@pytest.mark.parametrize("codec", CODECS)
def test_round_trip_every_message_type(codec: Any) -> None:
    for msg in all_messages(RUN):
        payload = encode(msg, codec=codec)
        assert message_type(payload) is type(msg)
        out = decode(payload, expected_run=RUN)
        assert messages_equal(msg, out), type(msg).__name__


def test_schema_table_matches_the_dataclasses() -> None:
    import dataclasses

    for cls, schema in _FIELDS.items():
        assert set(schema) == {f.name for f in dataclasses.fields(cls)}, cls.__name__


def test_decoded_arrays_are_read_only_views() -> None:
    msg = decode(encode(make_chunk(np.random.default_rng(0))))
    assert isinstance(msg, TransitionChunk)
    assert not msg.frames["first_person"].flags.writeable
    assert not msg.actions.flags.writeable
    msg.actions.copy()[0, 0] = 1.0  # a copy is writable


def test_frames_compress_and_big_endian_input_is_normalised() -> None:
    rng = np.random.default_rng(0)
    chunk = make_chunk(rng)
    assert len(encode(chunk, codec="zstd")) < len(encode(chunk, codec="none")) / 10
    w = Weights(
        run_id=RUN,
        sender="l",
        seq=0,
        policy_version=1,
        tensors={"w": np.arange(6, dtype=">f4").reshape(2, 3)},
    )
    out = decode(encode(w))
    assert isinstance(out, Weights)
    assert out.tensors["w"].dtype == np.dtype("<f4")
    np.testing.assert_array_equal(out.tensors["w"], np.arange(6).reshape(2, 3))


# ---- construction-time validation ---------------------------------------------------------


def chunk_kwargs(**over: Any) -> dict[str, Any]:
    T = 4
    kw: dict[str, Any] = dict(
        run_id=RUN,
        sender="a0",
        seq=0,
        policy_version=0,
        episode_id=0,
        first_step=0,
        frames={"cam_a": np.zeros((T + 1, 3, 8, 8), np.uint8)},
        actions=np.zeros((T, 2), np.float32),
        rewards=np.zeros(T, np.float32),
        terminated=np.zeros(T, bool),
        truncated=np.zeros(T, bool),
        success=np.zeros(T, bool),
    )
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"first_step": 3}, r"dim 0 must be 4"),  # K must be T when not opening the episode
        ({"frames": {"cam_a": np.zeros((4, 3, 8, 8), np.uint8)}}, r"dim 0 must be 5"),
        ({"frames": {"cam_a": np.zeros((5, 9, 8, 8), np.uint8)}}, r"dim 1 must be 3"),
        ({"frames": {"cam_a": np.zeros((5, 3, 8, 8), np.float32)}}, r"dtype uint8"),
        ({"frames": {}}, r"non-empty"),
        ({"frames": {"bad name": np.zeros((5, 3, 8, 8), np.uint8)}}, r"camera name"),
        (
            {
                "frames": {
                    "a": np.zeros((5, 3, 8, 8), np.uint8),
                    "b": np.zeros((5, 3, 4, 4), np.uint8),
                }
            },
            r"other cameras",
        ),
        ({"actions": np.zeros((4, 2), np.float64)}, r"actions must have dtype float32"),
        ({"actions": np.zeros((0, 2), np.float32)}, r"T >= 1"),
        ({"rewards": np.zeros(3, np.float32)}, r"rewards has shape"),
        ({"rewards": np.asarray([0, np.nan, 0, 0], np.float32)}, r"NaN"),
        ({"terminated": np.asarray([0, 1, 0, 0], bool)}, r"step 1 of 4 ends the episode"),
        ({"proprio": np.zeros((4, 2), np.float32)}, r"proprio has shape"),
        ({"seq": -1}, r"seq must be >= 0"),
        ({"seq": True}, r"seq must be an int"),
        ({"run_id": "a/b"}, r"run_id 'a/b'"),
        ({"schema_version": 0}, r"schema_version"),
    ],
)
def test_chunk_validation(over: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TransitionChunk(**chunk_kwargs(**over))


def test_valid_chunk_variants() -> None:
    TransitionChunk(**chunk_kwargs(terminated=np.asarray([0, 0, 0, 1], bool)))
    TransitionChunk(**chunk_kwargs(proprio=np.zeros((5, 4), np.float32)))
    c = TransitionChunk(**chunk_kwargs(seq=np.int64(3)))
    assert type(c.seq) is int and c.steps == 4 and c.cameras == ("cam_a",)


def test_weights_checksum_is_computed_and_verified() -> None:
    w = make_weights(np.random.default_rng(0))
    assert len(w.checksum) == 32
    with pytest.raises(ValueError, match="checksum"):
        Weights(
            run_id=RUN, sender="l", seq=0, policy_version=1, tensors=w.tensors, checksum="0" * 32
        )
    # a flipped bit inside a tensor's raw bytes, re-packed consistently: bad_checksum
    payload = encode(w)
    obj = body(payload)
    data = bytearray(obj["tensors"]["encoder.shared.weight"]["data"])
    data[100] ^= 0x10
    obj["tensors"]["encoder.shared.weight"]["data"] = bytes(data)
    assert reason(repack(payload, obj)) == "bad_checksum"
    # so does renaming a tensor
    obj = body(payload)
    obj["tensors"] = {k + "x": v for k, v in obj["tensors"].items()}
    assert reason(repack(payload, obj)) == "bad_checksum"


# ---- decode: every kind of bad input is a DecodeError with the right reason -------------------


def test_header_and_envelope_errors() -> None:
    good = encode(all_messages(RUN)[0])
    assert reason(b"") == "malformed"
    assert reason(b"XYZ\x01" + good[4:]) == "malformed"
    assert reason(MAGIC + b"\x00" + good[4:]) == "malformed"  # unknown tag
    assert reason(MAGIC + b"\x02" + good[4:]) == "malformed"  # a chunk's body under Weights' tag
    assert reason(good + b"\x00") == "malformed"  # trailing bytes
    assert reason(good, expected_run="another") == "foreign_run"
    assert reason(good, expect=Weights) == "wrong_type"
    assert reason("not bytes") == "malformed"  # type: ignore[arg-type]
    assert reason(MAGIC + b"\x01" + msgpack.packb([1, 2])) == "malformed"
    obj = body(good)
    for other in (SCHEMA_VERSION - 1, SCHEMA_VERSION + 1):  # an older or a newer build's
        assert reason(repack(good, {**obj, "schema_version": other})) == "old_schema"
    assert reason(repack(good, {**obj, "extra": 1})) == "malformed"
    del obj["rewards"]
    with pytest.raises(DecodeError, match=r"missing \['rewards'\]"):
        decode(repack(good, obj))


WRONG_VALUES: list[Any] = [None, True, 1, 1.5, "s", b"b", [1], {"k": 1}, -1, 2**64 - 1, 1e309]


def test_wrong_type_in_each_field_of_each_message() -> None:
    """Every field, every wrongly typed value: a DecodeError, or (if it is valid) a message."""
    n_errors = 0
    for msg in all_messages(RUN):
        payload = encode(msg)
        obj = body(payload)
        for name in obj:
            for v in WRONG_VALUES:
                if type(v) is type(obj[name]) and v == obj[name]:
                    continue
                try:
                    out = decode(repack(payload, {**obj, name: v}))
                except DecodeError:
                    n_errors += 1
                else:  # e.g. seq=1 instead of 0, or a valid str: still a valid message
                    assert type(out) is type(msg)
    assert n_errors > 500


def test_strict_scalar_types() -> None:
    payload = encode(all_messages(RUN)[3])  # Progress
    obj = body(payload)
    assert reason(repack(payload, {**obj, "utd": 1})) == "malformed"  # int for a float
    assert reason(repack(payload, {**obj, "updates": 200.0})) == "malformed"  # float for int
    assert reason(repack(payload, {**obj, "done": 0})) == "malformed"  # int for a bool
    assert reason(repack(payload, {**obj, "env_steps": True})) == "malformed"  # bool for an int
    assert reason(repack(payload, {**obj, "utd": float("nan")})) == "malformed"
    assert reason(repack(payload, {**obj, "drops": {"x": 1.0}})) == "malformed"


def array_field(msg_index: int, codec: Any = "zstd") -> tuple[bytes, dict[str, Any]]:
    payload = encode(all_messages(RUN)[msg_index], codec=codec)
    return payload, body(payload)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"dtype": "float32"}, "malformed"),  # frames must be uint8: size then mismatches
        ({"dtype": "object"}, "malformed"),
        ({"dtype": "complex64"}, "malformed"),
        ({"shape": [11, 3, 84, -84]}, "malformed"),
        ({"shape": [11, 3, 84, 84.0]}, "malformed"),
        ({"shape": [11, 3, 84, True]}, "malformed"),
        ({"shape": [11, 3, 84, 85]}, "malformed"),  # shape does not match the bytes
        ({"shape": [1] * 9}, "malformed"),
        ({"shape": [2**39, 2**39]}, "oversized"),
        ({"shape": [11, 3, 84, 84, 1000]}, "oversized"),
        ({"codec": "brotli"}, "malformed"),
        ({"codec": "none"}, "malformed"),
        ({"codec": "lz4"}, "malformed"),
        ({"data": "text"}, "malformed"),
        ({"data": b"\x28\xb5\x2f\xfd" + b"\x00" * 20}, "malformed"),
    ],
)
def test_frame_array_mutations(change: dict[str, Any], expected: str) -> None:
    payload, obj = array_field(0)
    obj["frames"]["first_person"] = {**obj["frames"]["first_person"], **change}
    assert reason(repack(payload, obj)) == expected


def test_shape_must_match_raw_bytes() -> None:
    payload, obj = array_field(0, codec="none")
    a = obj["actions"]
    obj["actions"] = {**a, "data": a["data"][:-1]}
    assert reason(repack(payload, obj)) == "malformed"
    obj["actions"] = {**a, "shape": [a["shape"][0], a["shape"][1] + 1]}
    assert reason(repack(payload, obj)) == "malformed"
    obj["actions"] = {**a, "extra": 1}
    assert reason(repack(payload, obj)) == "malformed"


def test_limits() -> None:
    rng = np.random.default_rng(0)
    chunk = encode(make_chunk(rng, T=20))
    assert reason(chunk, limits=Limits(max_payload_bytes=100)) == "oversized"
    assert reason(chunk, limits=Limits(max_frame_bytes=10_000)) == "oversized"
    assert reason(chunk, limits=Limits(max_steps=10)) == "oversized"
    assert reason(chunk, limits=Limits(max_decoded_bytes=500_000)) == "oversized"
    assert reason(chunk, limits=Limits(max_cameras=2)) == "malformed"
    assert reason(chunk, limits=Limits(cameras=frozenset({"first_person"}))) == "unknown_camera"
    decode(chunk, limits=Limits(cameras=frozenset(CAMERAS)))
    w = encode(make_weights(rng))
    assert reason(w, limits=Limits(max_tensor_bytes=1000)) == "oversized"
    assert reason(w, limits=Limits(max_tensors=2)) == "malformed"
    with pytest.raises(ValueError, match="max_steps"):
        Limits(max_steps=0)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize("codec", ["zstd", "lz4"])
def test_zip_bomb_is_rejected_without_allocating(codec: str) -> None:
    """1 GiB of zeros in a ~100 KB frame, with and without a declared content size."""
    gib, zeros = 1 << 30, bytes(1 << 20)
    bombs = []
    if codec == "zstd":
        for size in (-1, gib):  # -1: no content size in the frame header
            buf = io.BytesIO()
            with zstandard.ZstdCompressor(level=1, write_content_size=size > 0).stream_writer(
                buf, size=size, closefd=False
            ) as w:
                for _ in range(1024):
                    w.write(zeros)
            bombs.append(buf.getvalue())
    else:
        for store in (False, True):
            c = lz4.frame.LZ4FrameCompressor(content_checksum=False)
            parts = [c.begin(gib if store else 0)]
            parts += [c.compress(zeros) for _ in range(1024)]
            bombs.append(b"".join([*parts, c.flush()]))
    payload, obj = array_field(0)
    shape = obj["frames"]["first_person"]["shape"]
    before = rss_mb()
    for bomb in bombs:
        assert len(bomb) < 8 << 20
        for claimed in (shape, [1024, 1024, 1024]):  # honest small shape, or honest huge one
            obj["frames"]["first_person"] = {
                "dtype": "uint8",
                "shape": claimed,
                "codec": codec,
                "data": bomb,
            }
            t0 = time.perf_counter()
            r = reason(repack(payload, obj))
            assert time.perf_counter() - t0 < 0.5
            assert r in ("malformed", "oversized")
    assert rss_mb() - before < 200


def test_deep_nesting_and_huge_containers() -> None:
    good = encode(all_messages(RUN)[5])
    assert reason(MAGIC + b"\x05" + b"\x91" * 100_000) == "malformed"
    assert reason(MAGIC + b"\x05" + b"\xdd\xff\xff\xff\xff") in ("malformed", "oversized")
    assert reason(MAGIC + b"\x05" + b"\xdf\xff\xff\xff\xff") in ("malformed", "oversized")
    assert reason(MAGIC + b"\x05" + b"\xc6\x7f\xff\xff\xff") in ("malformed", "oversized")
    assert reason(good[:4] + b"\xc7\x01\x05x") == "malformed"  # an ext type
    assert reason(good[:4] + msgpack.packb({1: 2})) == "malformed"  # non-str map key
    assert reason(good[:4] + b"\x81\xa1\xff\x01") == "malformed"  # invalid utf-8 key


def test_run_info_holds_a_bounded_json_object() -> None:
    (info,) = [m for m in all_messages(RUN) if isinstance(m, RunInfo)]
    assert info.config_dict()["seed"] == 3
    payload = encode(info)
    back = decode(payload, expect=RunInfo)
    assert isinstance(back, RunInfo) and back.config == info.config
    obj = body(payload)
    bad = {
        "[1, 2]": "must be a JSON object",
        "{'seed': 1}": "not JSON",
        "[" * 100_000 + "]" * 100_000: "config must be a str of at most",
        "[" * 30_000 + "]" * 30_000: "not JSON",  # nesting past the recursion limit
        '{"x": "' + "y" * (64 * 1024) + '"}': "at most",
    }
    for text, why in bad.items():
        with pytest.raises(DecodeError) as e:
            decode(repack(payload, {**obj, "config": text}))
        assert e.value.reason == "malformed" and why in str(e.value), (text[:20], e.value)
    with pytest.raises(DecodeError, match="code_version is 65 characters"):
        decode(repack(payload, {**obj, "code_version": "x" * 65}))
    # a joiner asking for the config gets nothing else in its place
    assert reason(encode(all_messages(RUN)[5]), expect=RunInfo) == "wrong_type"


def test_chunk_encode_decode_speed() -> None:
    """10 steps x 3 cameras x 84x84: encode + decode in (well) under a millisecond or so."""
    chunk = make_chunk(np.random.default_rng(0), T=10, first_step=10)
    for codec in CODECS:
        payload = encode(chunk, codec=codec)
        n, t0 = 200, time.perf_counter()
        for _ in range(n):
            decode(encode(chunk, codec=codec), expected_run=RUN)
        per = (time.perf_counter() - t0) / n
        print(f"{codec}: {len(payload)} B, encode+decode {per * 1e6:.0f} us")
        assert per < 5e-3  # generous: shared CI machines; the benchmark reports the real number
