"""Replay buffer: stacks and next observations by index, streams, gaps, eviction, checkpoints.

Every frame encodes (camera, stream, episode, obs index) in its pixels and every action encodes
(stream, episode, step), so each sampled frame can be checked exactly against the transition it
belongs to.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from mvd.replay import ReplayBuffer
from mvd.types import Batch, ObsSpec

CAMS = ("cam_a", "cam_b")
H = W = 4


def spec(f: int = 1, proprio: int = 3, cams: tuple[str, ...] = CAMS, hw: int = H) -> ObsSpec:
    return ObsSpec(cameras=cams, image_shape=(3 * f, hw, hw), action_dim=3, proprio_dim=proprio)


def frame(cam: int, s: int, e: int, o: int) -> np.ndarray:
    x = np.empty((3, H, W), np.uint8)
    x[0] = cam * 16 + s
    x[1] = e % 256
    x[2] = o // 256
    x[2, 0] = o % 256
    return x


def chunk(
    s: int,
    e: int,
    first: int,
    T: int,
    end: str | None = None,
    cams: tuple[str, ...] = CAMS,
    proprio: bool = True,
) -> dict[str, Any]:
    """add_chunk kwargs for steps first .. first+T-1 of stream s, episode e."""
    obs = list(range(0 if first == 0 else first + 1, first + T + 1))
    done = np.zeros(T, bool)
    done[-1] = end is not None
    return dict(
        stream=f"actor{s}",
        episode_id=e,
        first_step=first,
        frames={c: np.stack([frame(i, s, e, o) for o in obs]) for i, c in enumerate(cams)},
        actions=np.array([[s, e, first + t] for t in range(T)], np.float32),
        rewards=np.arange(first, first + T, dtype=np.float32) + 0.5,
        terminated=done if end == "terminated" else np.zeros(T, bool),
        truncated=done if end == "truncated" else np.zeros(T, bool),
        proprio=np.array([[s, e, o] for o in obs], np.float32) if proprio else None,
    )


def episode(s: int, e: int, length: int, size: int, end: str = "terminated") -> Iterator[dict]:
    for first in range(0, length, size):
        T = min(size, length - first)
        yield chunk(s, e, first, T, end if first + T == length else None)


def check(batch: Batch, f: int, cams: tuple[str, ...] = CAMS) -> set[tuple[int, int, int]]:
    """Assert every sampled stack is exactly right; return the sampled (stream, episode, step)."""
    a = batch.action.numpy().astype(int)
    B = len(a)
    assert batch.reward.shape == (B, 1) and batch.not_done.shape == (B, 1)
    np.testing.assert_array_equal(batch.reward[:, 0].numpy(), a[:, 2] + 0.5)
    for b, (s, e, j) in enumerate(a):
        want_obs = [max(0, j - f + 1 + k) for k in range(f)]
        want_next = [max(0, j - f + 2 + k) for k in range(f)]
        for i, c in enumerate(cams):
            got = batch.obs[c][b].numpy()
            nxt = batch.next_obs[c][b].numpy()
            assert got.shape == (3 * f, H, W) and got.dtype == np.uint8
            exp = np.concatenate([frame(i, s, e, o) for o in want_obs])
            exp_next = np.concatenate([frame(i, s, e, o) for o in want_next])
            assert np.array_equal(got, exp), (s, e, j, c)
            assert np.array_equal(nxt, exp_next), (s, e, j, c)
        if batch.proprio is not None and batch.next_proprio is not None:
            np.testing.assert_array_equal(batch.proprio[b].numpy(), [s, e, j])
            np.testing.assert_array_equal(batch.next_proprio[b].numpy(), [s, e, j + 1])
    return {(int(s), int(e), int(j)) for s, e, j in a}


def sampled_set(buf: ReplayBuffer, f: int, n: int | None = None) -> set[tuple[int, int, int]]:
    """Sample 20x the buffer (every transition is hit with near certainty) and check each."""
    return check(buf.sample(n or 20 * len(buf), np.random.default_rng(1)), f)


@pytest.mark.parametrize("f", [1, 3])
def test_stacks_and_next_obs_across_episode_boundaries(f: int) -> None:
    buf = ReplayBuffer(spec(f), capacity=1000)
    want = set()
    for e, length in enumerate([1, 2, 5, 7, 4]):
        for kw in episode(0, e, length, 3):
            buf.add_chunk(**kw)
        want |= {(0, e, j) for j in range(length)}
    assert len(buf) == len(want) == buf.env_steps_added
    assert sampled_set(buf, f) == want
    assert buf.dropped == 0 and buf.gaps == 0


def test_two_interleaved_streams() -> None:
    f = 2
    buf = ReplayBuffer(spec(f), capacity=1000)
    a = list(episode(0, 0, 23, 4)) + list(episode(0, 1, 5, 4))
    b = list(episode(1, 7, 9, 3)) + list(episode(1, 8, 11, 3))
    for i in range(max(len(a), len(b))):
        for kws in (a, b):
            if i < len(kws):
                assert buf.add_chunk(**kws[i]) == len(kws[i]["actions"])
    want = {(0, 0, j) for j in range(23)} | {(0, 1, j) for j in range(5)}
    want |= {(1, 7, j) for j in range(9)} | {(1, 8, j) for j in range(11)}
    assert len(buf) == len(want)
    assert sampled_set(buf, f) == want


def test_gap_drops_only_what_cannot_be_linked() -> None:
    f = 3
    buf = ReplayBuffer(spec(f), capacity=1000)
    buf.add_chunk(**chunk(0, 0, 0, 5))  # steps 0-4
    buf.add_chunk(**chunk(1, 0, 0, 5))  # another stream, unaffected
    # steps 5-9 of stream 0 are lost: steps 10-12 need obs 10 (lost) in their stack
    assert buf.add_chunk(**chunk(0, 0, 10, 5)) == 2
    assert (buf.dropped, buf.gaps) == (3, 1)
    assert buf.add_chunk(**chunk(0, 0, 15, 5, "terminated")) == 5  # links to the resynced run
    assert buf.add_chunk(**chunk(1, 0, 5, 3)) == 3
    # a late duplicate is dropped whole and leaves the stream as it was
    assert buf.add_chunk(**chunk(1, 0, 5, 3)) == 0
    assert buf.add_chunk(**chunk(1, 0, 8, 2, "truncated")) == 2
    # first_step > 0 for an unseen episode, shorter than the stack: nothing can be linked
    assert buf.add_chunk(**chunk(0, 1, 4, 2)) == 0
    assert buf.add_chunk(**chunk(0, 1, 6, 3)) == 2  # obs 5, 6 held: steps 7, 8 have full stacks
    # the next episode start resumes normally
    assert buf.add_chunk(**chunk(0, 2, 0, 3)) == 3
    assert (buf.dropped, buf.gaps) == (3 + 3 + 2 + 1, 2)
    want = {(0, 0, j) for j in (0, 1, 2, 3, 4, 13, 14, 15, 16, 17, 18, 19)}
    want |= {(1, 0, j) for j in range(10)} | {(0, 1, 7), (0, 1, 8)}
    want |= {(0, 2, j) for j in range(3)}
    assert len(buf) == len(want) == buf.env_steps_added
    assert sampled_set(buf, f) == want


def test_gap_with_frame_stack_one_keeps_all_but_the_link() -> None:
    buf = ReplayBuffer(spec(1), capacity=100)
    buf.add_chunk(**chunk(0, 0, 0, 4))
    assert buf.add_chunk(**chunk(0, 0, 8, 4)) == 3
    assert sampled_set(buf, 1) == {(0, 0, j) for j in (0, 1, 2, 3, 9, 10, 11)}


def test_terminated_and_truncated_set_not_done() -> None:
    buf = ReplayBuffer(spec(1), capacity=100)
    for kw in episode(0, 0, 4, 2, "terminated"):
        buf.add_chunk(**kw)
    for kw in episode(0, 1, 4, 2, "truncated"):
        buf.add_chunk(**kw)
    batch = buf.sample(400, np.random.default_rng(0))
    check(batch, 1)
    e, j = batch.action[:, 1].numpy(), batch.action[:, 2].numpy()
    want = np.where((e == 0) & (j == 3), 0.0, 1.0)
    np.testing.assert_array_equal(batch.not_done[:, 0].numpy(), want)
    assert batch.not_done.dtype == torch.float32


def _reference_run(buf: ReplayBuffer, steps: int, seed: int) -> list[tuple[int, int, int]]:
    """Two streams, random episode lengths and chunk sizes, a few lost and late chunks.

    Returns the stored transitions in arrival order (the buffer keeps the newest of them).
    """
    rng = np.random.default_rng(seed)
    f = buf.spec.frame_stack
    stored: list[tuple[int, int, int]] = []
    plans = [
        [kw for e in range(1000) for kw in episode(s, e, int(rng.integers(1, 30)), 5)]
        for s in range(2)
    ]
    pos = [0, 0]
    first_obs: dict[tuple[int, int], int] = {}  # (s, e) -> first obs index of the run held
    while len(stored) < steps:
        s = int(rng.integers(2))
        kw = plans[s][pos[s]]
        pos[s] += 1
        e, first, T = kw["episode_id"], kw["first_step"], len(kw["actions"])
        if first > 0 and rng.random() < 0.05:  # lost on the wire
            first_obs.pop((s, e), None)
            continue
        if first == 0:
            first_obs[(s, e)] = 0
        elif (s, e) not in first_obs:
            first_obs[(s, e)] = first + 1
        lo = first_obs[(s, e)]
        kept = [(s, e, j) for j in range(first, first + T) if lo == 0 or j - f + 1 >= lo]
        assert buf.add_chunk(**kw) == len(kept)
        stored += kept
        if first > 0 and rng.random() < 0.05:  # a late duplicate of what just came
            assert buf.add_chunk(**kw) == 0
    return stored


@pytest.mark.parametrize("f", [1, 3])
def test_eviction_and_wrap_around_keep_exactly_the_newest(f: int) -> None:
    # min_episode_len=1: the frame pool holds even 1-step episodes, so FIFO is exact.
    buf = ReplayBuffer(spec(f), capacity=60, min_episode_len=1)
    stored = _reference_run(buf, 60 * 7, seed=f)
    assert len(buf) == 60 and buf.frame_evictions == 0
    assert buf.gaps > 0 and buf.dropped > 0 and buf.env_steps_added == len(stored)
    assert sampled_set(buf, f) == set(stored[-60:])


@pytest.mark.parametrize("f", [1, 3])
def test_tight_frame_pool_evicts_early_but_never_samples_overwritten_frames(f: int) -> None:
    # default sizing assumes 50-step episodes; these are 1-29 steps, so frames run out first
    buf = ReplayBuffer(spec(f), capacity=200, max_streams=0)
    stored = _reference_run(buf, 200 * 6, seed=10 + f)
    assert buf.frame_evictions > 0 and 150 < len(buf) < 200
    got = sampled_set(buf, f)
    assert got == set(stored[-len(buf) :])


def test_checks_after_every_chunk_through_many_wraps() -> None:
    f = 2
    buf = ReplayBuffer(spec(f), capacity=30, max_streams=0)
    rng = np.random.default_rng(3)
    for e in range(60):
        for kw in episode(e % 3, e, int(rng.integers(1, 12)), 4):
            buf.add_chunk(**kw)
            check(buf.sample(32, rng), f)


def test_nbytes_is_frames_plus_small_arrays() -> None:
    C, f, cams = 10_000, 1, ("a", "b", "c")
    buf = ReplayBuffer(spec(f, proprio=0, cams=cams, hw=84), capacity=C)
    frames = len(cams) * 84 * 84 * 3 * C
    small = C * ((f + 1) * 4 + 3 * 4 + 4 + 2)  # frame indices, action, reward, flags
    assert frames + small <= buf.nbytes <= 1.05 * (frames + small)


def test_state_dict_round_trip_and_save_load(tmp_path: Any) -> None:
    f = 3
    buf = ReplayBuffer(spec(f), capacity=50, seed=4)
    _reference_run(buf, 120, seed=5)
    buf.add_chunk(**chunk(0, 500, 0, 3))  # stream 0 mid-episode: its history must survive
    other = ReplayBuffer(spec(f), capacity=50, seed=99)
    other.load_state_dict(buf.state_dict())
    path = tmp_path / "replay.npz"
    buf.save(path)
    third = ReplayBuffer(spec(f), capacity=50)
    third.load(path)
    for b in (other, third):
        assert len(b) == len(buf) and b.env_steps_added == buf.env_steps_added
        assert (b.dropped, b.gaps) == (buf.dropped, buf.gaps)
    for b in (buf, other, third):
        b.add_chunk(**chunk(0, 500, 3, 4))
    batches = [b.sample(64, np.random.default_rng(7)) for b in (buf, other, third)]
    batches += [b.sample(64) for b in (buf, other, third)]  # own generators restored too
    for i, k in [(0, 1), (0, 2), (3, 4), (3, 5)]:  # same generator -> identical batches
        x, y = batches[i], batches[k]
        for c in CAMS:
            assert torch.equal(x.obs[c], y.obs[c]) and torch.equal(x.next_obs[c], y.next_obs[c])
        assert torch.equal(x.action, y.action)
    check(batches[0], f)
    with pytest.raises(ValueError):
        ReplayBuffer(spec(f), capacity=51).load_state_dict(buf.state_dict())
    with pytest.raises(ValueError):
        ReplayBuffer(spec(1), capacity=50).load_state_dict(buf.state_dict())


def _bad_inputs() -> list[tuple[str, dict[str, Any]]]:
    good = chunk(0, 1, 3, 4)
    bad: list[tuple[str, dict[str, Any]]] = []

    def variant(name: str, **change: Any) -> None:
        bad.append((name, {**good, **change}))

    fr = good["frames"]
    variant("unknown camera", frames={**fr, "cam_z": fr["cam_a"]})
    variant("missing camera", frames={"cam_a": fr["cam_a"]})
    variant("float frames", frames={c: v.astype(np.float32) for c, v in fr.items()})
    variant(
        "K = T + 1 for first_step > 0",
        frames={c: np.concatenate([v, v[:1]]) for c, v in fr.items()},
    )
    variant("wrong H", frames={c: v[:, :, :2] for c, v in fr.items()})
    variant("action dim", actions=good["actions"][:, :2])
    variant("rewards length", rewards=good["rewards"][:3])
    variant("nan reward", rewards=np.full(4, np.nan, np.float32))
    variant("int flags", terminated=np.zeros(4, np.int64))
    variant("done before the end", terminated=np.array([True, False, False, False]))
    variant("no proprio", proprio=None)
    variant("proprio shape", proprio=good["proprio"][:, :2])
    variant("negative first_step", first_step=-1)
    variant("float episode id", episode_id=1.0)
    start = chunk(0, 2, 0, 2)
    bad.append(
        (
            "K = T for first_step 0",
            {**start, "frames": {c: v[1:] for c, v in start["frames"].items()}},
        )
    )
    return bad


def test_malformed_input_raises_and_changes_nothing() -> None:
    buf = ReplayBuffer(spec(2), capacity=40)
    buf.add_chunk(**chunk(0, 1, 0, 3))
    before = buf.state_dict()
    for name, kw in _bad_inputs():
        with pytest.raises(ValueError):
            buf.add_chunk(**kw)
        after = buf.state_dict()
        assert before.keys() == after.keys()
        for k in before:
            assert np.array_equal(before[k], after[k]), (name, k)
    assert buf.add_chunk(**chunk(0, 1, 3, 4)) == 4  # the stream still continues
    assert sampled_set(buf, 2) == {(0, 1, j) for j in range(7)}
    with pytest.raises(ValueError):
        ReplayBuffer(spec(1), capacity=5).add_chunk(**chunk(0, 0, 0, 6))  # longer than capacity


def test_sample_from_empty_raises() -> None:
    with pytest.raises(ValueError):
        ReplayBuffer(spec(1), capacity=10).sample(4)


def test_add_step_from_stacked_env_obs() -> None:
    f = 3
    buf = ReplayBuffer(spec(f), capacity=100)

    def env_obs(e: int, o: int) -> dict[str, np.ndarray]:
        stack = [frame(i, 0, e, max(0, o - f + 1 + k)) for i in range(2) for k in range(f)]
        return {
            "cam_a": np.concatenate(stack[:f]),
            "cam_b": np.concatenate(stack[f:]),
            "proprio": np.array([0, e, o], np.float32),
        }

    for e, length in enumerate([4, 2]):
        for j in range(length):
            done = j == length - 1
            n = buf.add_step(
                "actor0", env_obs(e, j), [0, e, j], j + 0.5, done, False, env_obs(e, j + 1)
            )
            assert n == 1
    # an env reset without a done flag starts a new episode (obs != the last next_obs)
    buf.add_step("actor0", env_obs(2, 0), [0, 2, 0], 0.5, False, False, env_obs(2, 1))
    buf.add_step("actor0", env_obs(3, 0), [0, 3, 0], 0.5, False, False, env_obs(3, 1))
    buf.add_step("actor0", env_obs(3, 1), [0, 3, 1], 1.5, False, True, env_obs(3, 2))
    want = {(0, 0, j) for j in range(4)} | {(0, 1, 0), (0, 1, 1), (0, 2, 0), (0, 3, 0), (0, 3, 1)}
    assert sampled_set(buf, f) == want
    with pytest.raises(ValueError):
        buf.add_step(
            "actor0",
            {"cam_a": np.zeros((3, H, W), np.uint8)},
            [0, 0, 0],
            0.0,
            False,
            False,
            env_obs(0, 0),
        )


def test_more_streams_than_the_pool_holds_releases_the_stalest_history() -> None:
    f = 3
    buf = ReplayBuffer(spec(f, proprio=0), capacity=20, max_streams=0)
    for s in range(12):  # each open episode pins its last 3 frames: 36 > the pool's 25 slots
        kw = chunk(s, 0, 0, 2)
        with pytest.raises(ValueError):  # proprio given but the spec has none
            buf.add_chunk(**kw)
        kw["proprio"] = None
        assert buf.add_chunk(**kw) == 2
    assert buf.frame_evictions > 0
    assert buf.add_chunk(**chunk(11, 0, 2, 2, proprio=False)) == 2  # newest kept its history
    assert buf.add_chunk(**chunk(0, 0, 2, 2, proprio=False)) == 0  # stalest lost it: a gap
    assert buf.gaps == 1
    buf.forget_stream("actor11")
    assert buf.add_chunk(**chunk(11, 0, 4, 4, proprio=False)) == 1
    got = check(buf.sample(400, np.random.default_rng(0)), f)
    assert got <= {(s, 0, j) for s in range(12) for j in range(8)}
