"""Multi-camera replay: every camera frame stored once, stacks and next observations by index.

Chunks carry only new frames; a reference-counted frame pool holds them and a transition ring
indexes its slots (obs and next-obs stacks), so nothing sampled is ever overwritten; a chunk
that does not continue its stream (a gap) loses the transitions whose stack would reach behind
it, counted in `dropped`. The design in full: docs/design/mvd.replay.md.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike

from mvd.types import Batch, ObsSpec

_STATE_VERSION = 1
_MASK64 = (1 << 64) - 1


@dataclass
class _Stream:
    """Where one actor's stream stands (see the module docstring)."""

    episode_id: int
    next_step: int
    """The step index the next chunk of this episode starts at (= obs index of the newest frame)."""
    base_obs: int
    """First obs index of the contiguous run held: 0 when it reaches the reset (padding allowed)."""
    ended: bool
    """The last chunk ended the episode (terminated or truncated)."""
    hist: np.ndarray
    """int32 (H,): frame slots of obs next_step-H+1 .. next_step (H <= f), each pinned once."""
    last_used: int


@dataclass(frozen=True)
class _Chunk:
    """A validated chunk of T steps and K frames, cast to the stored dtypes.

    frames: per camera (spec order) uint8 (K, 3, H, W); proprio float32 (K, P) or None;
    action float32 (T, A); reward float32 (T,); terminated, truncated bool (T,).
    """

    T: int
    frames: tuple[np.ndarray, ...]
    proprio: np.ndarray | None
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


class ReplayBuffer:
    """FIFO replay of multi-camera transitions; frames stored once, stacks assembled by index.

    `spec.image_shape` is the stacked observation the agent sees, (3 * frame_stack, H, W).
    `capacity` counts transitions. `min_episode_len` and `max_streams` size the frame pool (see
    the module docstring); `seed` seeds the default sampling generator; tensors of `sample` are
    put on `device`.
    """

    def __init__(
        self,
        spec: ObsSpec,
        capacity: int = 100_000,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        min_episode_len: int = 50,
        max_streams: int = 16,
    ) -> None:
        c3, H, W = spec.image_shape
        if c3 < 3 or c3 % 3 or H < 1 or W < 1:
            raise ValueError(
                f"spec.image_shape={spec.image_shape}: expected (3 * frame_stack, H, W)"
            )
        if not spec.cameras or len(set(spec.cameras)) != len(spec.cameras):
            raise ValueError(f"spec.cameras={spec.cameras}: expected distinct camera names")
        for name, v in (("capacity", capacity), ("min_episode_len", min_episode_len)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r}: expected an integer >= 1")
        if isinstance(max_streams, bool) or not isinstance(max_streams, int) or max_streams < 0:
            raise ValueError(f"max_streams={max_streams!r}: expected an integer >= 0")
        self.spec = spec
        self.capacity = capacity
        self.device = torch.device(device)
        f = spec.frame_stack
        self._f = f
        self.frame_capacity = (
            capacity + math.ceil(capacity / min_episode_len) + max_streams * (f + 2) + f + 1
        )
        F, P, A = self.frame_capacity, spec.proprio_dim, spec.action_dim
        # np.zeros of a large array is a lazy calloc on Linux: pages become resident when written.
        self._frames = tuple(np.zeros((F, 3, H, W), np.uint8) for _ in spec.cameras)
        self._proprio_FP = np.zeros((F, P), np.float32)
        self._refcount_F = np.zeros(F, np.int32)
        # Free list as a stack, top at the end: slot 0 goes out first, freed slots are reused first.
        self._free_F = np.arange(F - 1, -1, -1, dtype=np.int32)
        self._n_free = F
        self._frames_high = 0  # 1 + the highest slot ever handed out (what a checkpoint holds)
        self._frame_idx_CS = np.zeros((capacity, f + 1), np.int32)
        self._action_CA = np.zeros((capacity, A), np.float32)
        self._reward_C = np.zeros(capacity, np.float32)
        self._terminated_C = np.zeros(capacity, np.bool_)
        self._truncated_C = np.zeros(capacity, np.bool_)
        self._head = 0  # next ring slot to write
        self._size = 0
        self._streams: dict[str, _Stream] = {}
        self._clock = 0  # chunks seen, for least-recently-used stream release
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.env_steps_added = 0
        """Transitions stored so far (the sum of add_chunk's return values)."""
        self.dropped = 0
        """Transitions received but not stored: unlinkable after a gap, or late/duplicate chunks."""
        self.gaps = 0
        """Chunks that did not continue their stream's episode (each starts a resync)."""
        self.frame_evictions = 0
        """Transitions evicted before the ring was full because the frame pool ran out."""

    # -- sizes ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._size

    @property
    def nbytes(self) -> int:
        """Bytes of the pre-allocated arrays (frames dominate; allocated lazily by the OS)."""
        arrays: tuple[np.ndarray, ...] = (
            *self._frames,
            self._proprio_FP,
            self._refcount_F,
            self._free_F,
            self._frame_idx_CS,
            self._action_CA,
            self._reward_C,
            self._terminated_C,
            self._truncated_C,
        )
        return int(sum(a.nbytes for a in arrays))

    # -- ingest --------------------------------------------------------------------------------
    def add_chunk(
        self,
        stream: str,
        episode_id: int,
        first_step: int,
        frames: Mapping[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        proprio: np.ndarray | None = None,
    ) -> int:
        """Store a chunk of T consecutive steps first_step .. first_step+T-1 of one episode.

        frames: camera -> uint8 (K, 3, H, W), the new observations only: K = T + 1 (reset obs,
        then the obs after each step) when first_step == 0, else K = T (the obs after each
        step). actions (T, A); rewards (T,); terminated, truncated bool (T,), True at most at
        the last step; proprio (K, P) aligned with frames, required iff spec.proprio_dim > 0.
        Returns the number of transitions stored. Raises ValueError on malformed input, before
        changing anything.
        """
        if not isinstance(stream, str):
            raise ValueError(f"stream={stream!r}: expected a str (the actor id)")
        for name, v in (("episode_id", episode_id), ("first_step", first_step)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise ValueError(f"{name}={v!r}: expected an integer")
        episode_id, first_step = int(episode_id), int(first_step)
        if first_step < 0:
            raise ValueError(f"first_step={first_step}: expected >= 0")
        c = self._check_chunk(first_step, frames, actions, rewards, terminated, truncated, proprio)
        with self._lock:
            return self._add(stream, episode_id, first_step, c)

    def add_step(
        self,
        stream: str,
        obs: Mapping[str, np.ndarray],
        action: ArrayLike,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs: Mapping[str, np.ndarray],
        proprio: np.ndarray | None = None,
        next_proprio: np.ndarray | None = None,
    ) -> int:
        """Store one transition from a serial loop, through the same core as `add_chunk`.

        obs / next_obs: the env's observation dicts, camera -> uint8 (3 * f, H, W) stacked or
        (3, H, W) single frame; only the newest frame (the last 3 channels) is kept. Proprio
        comes from the arguments or else from the dicts' "proprio" key. The step continues the
        stream's episode when `obs` shows the newest frame that the previous step's `next_obs`
        did and that episode has not ended; otherwise it starts a new episode (so an env reset
        without a done flag is handled). Do not mix add_step and add_chunk on one stream.
        """
        cams = self.spec.cameras
        for name, d in (("obs", obs), ("next_obs", next_obs)):
            extra = set(d) - set(cams) - {"proprio"}
            if extra:
                raise ValueError(f"{name} has unknown key(s) {sorted(extra)}; cameras: {cams}")
        new = [self._newest_frame(obs, cam, "obs") for cam in cams]
        nxt = [self._newest_frame(next_obs, cam, "next_obs") for cam in cams]
        p = n_p = None
        if self.spec.proprio_dim > 0:
            p = np.asarray(proprio if proprio is not None else obs.get("proprio"))
            n_p = np.asarray(next_proprio if next_proprio is not None else next_obs.get("proprio"))
        with self._lock:
            st = self._streams.get(stream)
            cont = (
                st is not None
                and not st.ended
                and len(st.hist) > 0
                and all(
                    np.array_equal(self._frames[i][st.hist[-1]], new[i]) for i in range(len(cams))
                )
            )
            if cont:
                assert st is not None
                episode_id, first_step = st.episode_id, st.next_step
                frames = {cam: nxt[i][None] for i, cam in enumerate(cams)}
                prop = None if n_p is None else n_p[None]
            else:
                episode_id, first_step = (0 if st is None else st.episode_id + 1), 0
                frames = {cam: np.stack([new[i], nxt[i]]) for i, cam in enumerate(cams)}
                prop = None if p is None or n_p is None else np.stack([p, n_p])
            return self.add_chunk(
                stream,
                episode_id,
                first_step,
                frames,
                np.asarray(action, np.float32).reshape(1, -1),
                np.array([reward], np.float32),
                np.array([terminated], np.bool_),
                np.array([truncated], np.bool_),
                prop,
            )

    def forget_stream(self, stream: str) -> None:
        """Release a stream's pinned history (its actor is gone); its next chunk is a gap."""
        with self._lock:
            st = self._streams.pop(stream, None)
            if st is not None:
                self._release(st.hist)

    # -- sampling ------------------------------------------------------------------------------
    def sample(self, batch_size: int, generator: np.random.Generator | None = None) -> Batch:
        """A batch drawn uniformly (with replacement) from the valid transitions.

        obs / next_obs: camera -> uint8 (B, 3 * f, H, W), frames oldest first; action (B, A);
        reward (B, 1); not_done (B, 1) = 1 - terminated (truncation still bootstraps); proprio
        and next_proprio (B, P) of the newest frame of each stack when spec.proprio_dim > 0.
        `generator` defaults to the buffer's own (seeded, checkpointed) generator.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r}: expected an integer >= 1")
        g = self._rng if generator is None else generator
        f, (c3, H, W), B = self._f, self.spec.image_shape, batch_size
        with self._lock:
            if self._size == 0:
                raise ValueError("sample() from an empty replay buffer")
            i_B = (self._head - self._size + g.integers(0, self._size, size=B)) % self.capacity
            idx_BS = self._frame_idx_CS[i_B]
            obs_BF, next_BF = idx_BS[:, :f], idx_BS[:, 1:]
            obs: dict[str, torch.Tensor] = {}
            next_obs: dict[str, torch.Tensor] = {}
            for cam, fr in zip(self.spec.cameras, self._frames, strict=True):
                # np.take on axis 0 is the fastest gather measured here (benchmarks/bench_replay.py)
                obs[cam] = self._tensor(np.take(fr, obs_BF, axis=0).reshape(B, c3, H, W))
                next_obs[cam] = self._tensor(np.take(fr, next_BF, axis=0).reshape(B, c3, H, W))
            action = self._tensor(self._action_CA[i_B])
            reward = self._tensor(self._reward_C[i_B, None])
            not_done = self._tensor(1.0 - self._terminated_C[i_B, None].astype(np.float32))
            proprio = next_proprio = None
            if self.spec.proprio_dim > 0:
                proprio = self._tensor(self._proprio_FP[idx_BS[:, f - 1]])
                next_proprio = self._tensor(self._proprio_FP[idx_BS[:, f]])
        return Batch(obs, next_obs, action, reward, not_done, proprio, next_proprio)

    # -- checkpointing -------------------------------------------------------------------------
    def state_dict(self, copy: bool = True) -> dict[str, np.ndarray]:
        """Everything needed to restore the buffer exactly, as numpy arrays (no pickle).

        Frames are saved up to the highest slot ever used. With copy=False the arrays may be
        views of the live storage (what `save` uses, to avoid copying GBs): use them before
        adding more data.
        """
        with self._lock:
            hi = self._frames_high
            S, f = len(self._streams), self._f
            streams = list(self._streams.items())
            hist_SH = np.full((S, f), -1, np.int32)
            for s, (_, st) in enumerate(streams):
                hist_SH[s, : len(st.hist)] = st.hist
            rng = self._rng.bit_generator.state
            if rng["bit_generator"] != "PCG64":
                raise ValueError(f"cannot checkpoint a {rng['bit_generator']} generator")
            s_, inc = rng["state"]["state"], rng["state"]["inc"]
            meta = [
                _STATE_VERSION,
                self.capacity,
                self.frame_capacity,
                self.spec.action_dim,
                self.spec.proprio_dim,
                self._head,
                self._size,
                self._n_free,
                hi,
                self._clock,
                self.env_steps_added,
                self.dropped,
                self.gaps,
                self.frame_evictions,
            ]
            out: dict[str, np.ndarray] = {
                "meta": np.array(meta, np.int64),
                "cameras": np.array(self.spec.cameras, dtype=str),
                "image_shape": np.array(self.spec.image_shape, np.int64),
                "proprio": self._proprio_FP[:hi],
                "refcount": self._refcount_F,
                "free": self._free_F[: self._n_free],
                "frame_idx": self._frame_idx_CS,
                "action": self._action_CA,
                "reward": self._reward_C,
                "terminated": self._terminated_C,
                "truncated": self._truncated_C,
                "stream_names": np.array([n for n, _ in streams] or [""], dtype=str)[:S],
                "stream_ints": np.array(
                    [
                        [st.episode_id, st.next_step, st.base_obs, st.ended, st.last_used]
                        for _, st in streams
                    ],
                    np.int64,
                ).reshape(S, 5),
                "stream_hist": hist_SH,
                "rng": np.array(
                    [
                        s_ >> 64,
                        s_ & _MASK64,
                        inc >> 64,
                        inc & _MASK64,
                        rng["has_uint32"],
                        rng["uinteger"],
                    ],
                    np.uint64,
                ),
            }
            for i, fr in enumerate(self._frames):
                out[f"frames_{i}"] = fr[:hi]
            if copy:
                out = {k: v.copy() for k, v in out.items()}
            return out

    def load_state_dict(self, state: Mapping[str, np.ndarray | Iterable[np.ndarray]]) -> None:
        """Restore from `state_dict()` (or an np.load of `save`); ValueError if it doesn't fit.

        The large arrays (frames, proprio, refcount, free, frame_idx, action, reward, flags) may
        also come as iterables of consecutive row blocks: a compressed checkpoint is decoded
        block by block straight into the frame pool, never held twice. Should anything fail
        once the buffer is being written (a short block stream, a decode error), the buffer is
        left empty, never half restored.
        """
        meta = np.asarray(state["meta"])
        cams = tuple(str(c) for c in np.asarray(state["cameras"]))
        shape = tuple(int(v) for v in np.asarray(state["image_shape"]))
        want = (self.capacity, self.frame_capacity, self.spec.action_dim, self.spec.proprio_dim)
        got = tuple(int(v) for v in meta[1:5])
        if int(meta[0]) != _STATE_VERSION or cams != self.spec.cameras:
            raise ValueError(
                f"replay state v{int(meta[0])} cameras {cams} does not fit this buffer"
            )
        if shape != self.spec.image_shape or got != want:
            raise ValueError(
                f"replay state (image_shape, capacity, frame_capacity, action_dim, proprio_dim) = "
                f"{shape}, {got} does not fit this buffer's {self.spec.image_shape}, {want}"
            )
        head, size, n_free, hi, clock, added, dropped, gaps, fevict = (int(v) for v in meta[5:])
        with self._lock:
            try:
                for i, fr in enumerate(self._frames):
                    _fill_rows(f"frames_{i}", fr[:hi], state[f"frames_{i}"])
                _fill_rows("proprio", self._proprio_FP[:hi], state["proprio"])
                _fill_rows("refcount", self._refcount_F, state["refcount"])
                _fill_rows("free", self._free_F[:n_free], state["free"])
                for name, arr in (
                    ("frame_idx", self._frame_idx_CS),
                    ("action", self._action_CA),
                    ("reward", self._reward_C),
                    ("terminated", self._terminated_C),
                    ("truncated", self._truncated_C),
                ):
                    _fill_rows(name, arr, state[name])
                names = np.asarray(state["stream_names"])
                ints = np.asarray(state["stream_ints"])
                hist = np.asarray(state["stream_hist"])
                self._streams = {
                    str(n): _Stream(
                        int(e), int(nx), int(b), bool(en), h[h >= 0].astype(np.int32), int(lu)
                    )
                    for n, (e, nx, b, en, lu), h in zip(names, ints, hist, strict=True)
                }
                r = [int(v) for v in np.asarray(state["rng"])]
                self._rng.bit_generator.state = {
                    "bit_generator": "PCG64",
                    "state": {"state": r[0] << 64 | r[1], "inc": r[2] << 64 | r[3]},
                    "has_uint32": r[4],
                    "uinteger": r[5],
                }
            except BaseException:
                self._clear()
                raise
            self._head, self._size, self._n_free, self._frames_high = head, size, n_free, hi
            self._clock, self.env_steps_added, self.dropped = clock, added, dropped
            self.gaps, self.frame_evictions = gaps, fevict

    def save(self, path: str | Path) -> None:
        """Write the buffer to `path` with np.savez (uncompressed; numpy appends .npz if absent)."""
        with self._lock:
            np.savez(path, **self.state_dict(copy=False))  # type: ignore[arg-type]

    def load(self, path: str | Path) -> None:
        """Restore from a file written by `save` (allow_pickle=False; read one array at a time)."""
        with np.load(path, allow_pickle=False) as z:
            self.load_state_dict(z)

    # -- internals -----------------------------------------------------------------------------
    def _clear(self) -> None:
        """Empty the buffer (as constructed; the sampling generator is left as it is)."""
        F = self.frame_capacity
        self._refcount_F[:] = 0
        self._free_F[:] = np.arange(F - 1, -1, -1, dtype=np.int32)
        self._n_free, self._frames_high = F, 0
        for arr in (
            self._frame_idx_CS,
            self._action_CA,
            self._reward_C,
            self._terminated_C,
            self._truncated_C,
        ):
            arr.fill(0)
        self._head = self._size = self._clock = 0
        self._streams = {}
        self.env_steps_added = self.dropped = self.gaps = self.frame_evictions = 0

    def _add(self, stream: str, episode_id: int, first_step: int, c: _Chunk) -> int:
        f, T = self._f, c.T
        self._clock += 1
        st = self._streams.get(stream)
        if st is not None and st.episode_id == episode_id and 0 < first_step < st.next_step:
            st.last_used = self._clock  # late or duplicate: keep the stream as it was
            self.dropped += T
            return 0
        if first_step == 0:
            hist_H, o_lo, base = np.zeros(0, np.int32), 0, 0
        elif (
            st is not None
            and not st.ended
            and st.episode_id == episode_id
            and first_step == st.next_step
        ):
            hist_H, o_lo, base = st.hist, first_step - len(st.hist) + 1, st.base_obs
        else:
            self.gaps += 1
            hist_H, o_lo, base = np.zeros(0, np.int32), first_step + 1, first_step + 1
        if st is not None and hist_H is not st.hist:
            self._release(st.hist)  # the old history is not needed: free it before allocating
            st.hist = np.zeros(0, np.int32)

        # obs indices j-f+1 .. j+1 of every step j; clipped to the reset frame only from a reset.
        j_T = first_step + np.arange(T)
        o_TS = j_T[:, None] + np.arange(-f + 1, 2)[None, :]
        if base == 0:
            o_TS = np.maximum(o_TS, 0)
        keep_T = o_TS[:, 0] >= o_lo
        n = int(keep_T.sum())

        if self._size + n > self.capacity:
            self._evict(self._size + n - self.capacity)
        K = len(c.frames[0])
        self._make_frame_room(K, stream)
        slots_K = self._free_F[self._n_free - K : self._n_free][::-1].copy()
        self._n_free -= K
        self._frames_high = max(self._frames_high, int(slots_K.max()) + 1)
        for fr, new in zip(self._frames, c.frames, strict=True):
            fr[slots_K] = new
        if c.proprio is not None:
            self._proprio_FP[slots_K] = c.proprio

        comb = np.concatenate([hist_H, slots_K])  # frame slots of obs o_lo, o_lo + 1, ...
        idx_nS = comb[o_TS[keep_T] - o_lo]
        w = (self._head + np.arange(n)) % self.capacity
        self._frame_idx_CS[w] = idx_nS
        self._action_CA[w] = c.action[keep_T]
        self._reward_C[w] = c.reward[keep_T]
        self._terminated_C[w] = c.terminated[keep_T]
        self._truncated_C[w] = c.truncated[keep_T]
        np.add.at(self._refcount_F, idx_nS.ravel(), 1)
        self._head = (self._head + n) % self.capacity
        self._size += n

        ended = bool(c.terminated[-1] or c.truncated[-1])
        new_hist_H = np.zeros(0, np.int32) if ended else comb[-min(f, len(comb)) :].copy()
        np.add.at(self._refcount_F, new_hist_H, 1)  # pin the new history before unpinning the old
        if st is not None and len(st.hist):
            self._release(st.hist)
        unused = slots_K[self._refcount_F[slots_K] == 0]  # e.g. a gap chunk too short to keep
        self._push_free(unused)
        self._streams[stream] = _Stream(
            episode_id, first_step + T, base, ended, new_hist_H, self._clock
        )
        self.env_steps_added += n
        self.dropped += T - n
        return n

    def _evict(self, n: int) -> None:
        """Drop the n oldest transitions and release their frame references."""
        slots = (self._head - self._size + np.arange(n)) % self.capacity
        self._release(self._frame_idx_CS[slots].ravel())
        self._size -= n

    def _make_frame_room(self, K: int, stream: str) -> None:
        """Free frame slots until K are available: oldest transitions first, then stale pins."""
        while self._n_free < K and self._size > 0:
            n = min(self._size, max(1, K - self._n_free))
            self._evict(n)
            self.frame_evictions += n
        while self._n_free < K:  # only with more streams than the pool has room for
            others = [
                (st.last_used, s) for s, st in self._streams.items() if s != stream and len(st.hist)
            ]
            _, stale = min(others)  # non-empty: K + f <= frame_capacity is checked on input
            self.forget_stream(stale)

    def _release(self, refs: np.ndarray) -> None:
        if len(refs) == 0:
            return
        np.subtract.at(self._refcount_F, refs, 1)
        cand = np.unique(refs)
        self._push_free(cand[self._refcount_F[cand] == 0])

    def _push_free(self, slots: np.ndarray) -> None:
        self._free_F[self._n_free : self._n_free + len(slots)] = slots
        self._n_free += len(slots)

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x)).to(self.device)

    def _newest_frame(self, obs: Mapping[str, np.ndarray], cam: str, name: str) -> np.ndarray:
        if cam not in obs:
            raise ValueError(f"{name} lacks camera {cam!r}; cameras: {self.spec.cameras}")
        x = np.asarray(obs[cam])
        _, H, W = self.spec.image_shape
        if x.ndim != 3 or x.shape[0] not in (3, self.spec.image_shape[0]) or x.shape[1:] != (H, W):
            raise ValueError(
                f"{name}[{cam!r}] has shape {x.shape}: expected (3, {H}, {W}) or "
                f"{self.spec.image_shape}"
            )
        return x[-3:]

    def _check_chunk(
        self,
        first_step: int,
        frames: Mapping[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        proprio: np.ndarray | None,
    ) -> _Chunk:
        spec = self.spec
        action_TA = np.asarray(actions)
        if action_TA.ndim != 2 or action_TA.shape[1] != spec.action_dim or len(action_TA) < 1:
            raise ValueError(
                f"actions has shape {action_TA.shape}: expected (T >= 1, {spec.action_dim})"
            )
        if len(action_TA) > self.capacity:
            raise ValueError(f"a chunk of {len(action_TA)} steps exceeds capacity={self.capacity}")
        T = len(action_TA)
        K = T + 1 if first_step == 0 else T
        if K + self._f > self.frame_capacity:
            raise ValueError(f"a chunk of {K} frames exceeds frame_capacity={self.frame_capacity}")
        reward_T = np.asarray(rewards)
        _check_numeric("actions", action_TA, (T, spec.action_dim))
        _check_numeric("rewards", reward_T, (T,))
        flags = []
        for name, x in (("terminated", terminated), ("truncated", truncated)):
            a = np.asarray(x)
            if a.shape != (T,) or a.dtype != np.bool_:
                raise ValueError(f"{name} is {a.dtype} {a.shape}: expected bool ({T},)")
            flags.append(a)
        if (flags[0][:-1] | flags[1][:-1]).any():
            raise ValueError("terminated/truncated before the last step: a chunk holds one episode")
        if not isinstance(frames, Mapping) or set(frames) != set(spec.cameras):
            keys = sorted(frames) if isinstance(frames, Mapping) else type(frames).__name__
            raise ValueError(f"frames has cameras {keys}: expected exactly {list(spec.cameras)}")
        _, H, W = spec.image_shape
        frames_KCHW = []
        for cam in spec.cameras:
            x = np.asarray(frames[cam])
            if x.shape != (K, 3, H, W) or x.dtype != np.uint8:
                raise ValueError(
                    f"frames[{cam!r}] is {x.dtype} {x.shape}: expected uint8 ({K}, 3, {H}, {W}) "
                    f"({'T + 1' if first_step == 0 else 'T'} frames for first_step={first_step})"
                )
            frames_KCHW.append(x)
        proprio_KP = None
        if spec.proprio_dim > 0:
            if proprio is None:
                raise ValueError(f"proprio is required: spec.proprio_dim={spec.proprio_dim}")
            proprio_KP = np.asarray(proprio)
            _check_numeric("proprio", proprio_KP, (K, spec.proprio_dim))
        elif proprio is not None and np.asarray(proprio).size > 0:
            raise ValueError("proprio given but spec.proprio_dim == 0")
        return _Chunk(
            T,
            tuple(frames_KCHW),
            None if proprio_KP is None else proprio_KP.astype(np.float32),
            action_TA.astype(np.float32),
            reward_T.astype(np.float32),
            flags[0],
            flags[1],
        )


def _fill_rows(name: str, dst: np.ndarray, src: np.ndarray | Iterable[np.ndarray]) -> None:
    """dst[:] = src, where src is an array of dst's shape or consecutive blocks of its rows."""
    blocks = [src] if isinstance(src, np.ndarray) else src
    at = 0
    for block in blocks:
        b = np.asarray(block)
        if b.shape[1:] != dst.shape[1:] or at + len(b) > len(dst):
            raise ValueError(
                f"replay state {name}: rows {b.shape} at row {at} do not fit {dst.shape}"
            )
        dst[at : at + len(b)] = b
        at += len(b)
    if at != len(dst):
        raise ValueError(f"replay state {name} holds {at} rows: expected {len(dst)}")


def _check_numeric(name: str, x: np.ndarray, shape: tuple[int, ...]) -> None:
    if x.shape != shape or x.dtype == np.bool_ or not np.issubdtype(x.dtype, np.number):
        raise ValueError(f"{name} is {x.dtype} {x.shape}: expected a real number array {shape}")
    if np.issubdtype(x.dtype, np.complexfloating) or not np.isfinite(x).all():
        raise ValueError(f"{name} holds non-finite or complex values")


__all__ = ["ReplayBuffer"]
