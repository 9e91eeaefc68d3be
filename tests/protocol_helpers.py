"""Builders, comparisons and spawn-safe child processes for the protocol tests.

Child functions are module-level so that the "spawn" start method can import them; each opens
its Zenoh session *after* the process started and closes it before returning.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from protocol import (
    ActReply,
    ActRequest,
    EvalResult,
    Heartbeat,
    Message,
    Progress,
    RunInfo,
    TransitionChunk,
    Weights,
    ZenohSettings,
    ZenohTransport,
    encode,
    keys,
)

CAMERAS = ("first_person", "third_person_front", "third_person_side")
SPAWN = mp.get_context("spawn")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def listen_settings(port: int, **kw: Any) -> ZenohSettings:
    return ZenohSettings(mode="peer", listen=(endpoint(port),), close_timeout_s=5.0, **kw)


def connect_settings(port: int, **kw: Any) -> ZenohSettings:
    return ZenohSettings(mode="peer", connect=(endpoint(port),), close_timeout_s=5.0, **kw)


def synthetic_frames(rng: np.random.Generator, K: int, H: int = 84, W: int = 84) -> np.ndarray:
    """A flat background with a moving square: compresses like rendered frames, not like noise."""
    f = np.empty((K, 3, H, W), np.uint8)
    f[:] = np.asarray([70, 90, 110], np.uint8)[None, :, None, None]
    y, x = rng.integers(0, max(1, H - 20)), rng.integers(0, max(1, W - 20))
    red = np.asarray([200, 40, 40], np.uint8)[:, None, None]
    for k in range(K):
        f[k, :, y : y + 16, (x + k) % W : (x + k) % W + 16] = red
    return f


def make_chunk(
    rng: np.random.Generator,
    *,
    run: str = "test-run",
    sender: str = "actor-0",
    seq: int = 0,
    T: int = 10,
    first_step: int = 0,
    cameras: tuple[str, ...] = CAMERAS,
    H: int = 84,
    W: int = 84,
    action_dim: int = 3,
    proprio_dim: int = 0,
    end: bool = False,
) -> TransitionChunk:
    K = T + 1 if first_step == 0 else T
    last = np.zeros(T, bool)
    last[-1] = end
    return TransitionChunk(
        run_id=run,
        sender=sender,
        seq=seq,
        policy_version=3,
        episode_id=7,
        first_step=first_step,
        frames={c: synthetic_frames(rng, K, H, W) for c in cameras},
        actions=rng.uniform(-1, 1, (T, action_dim)).astype(np.float32),
        rewards=rng.standard_normal(T).astype(np.float32),
        terminated=last.copy(),
        truncated=np.zeros(T, bool),
        success=rng.random(T) < 0.3,
        proprio=rng.standard_normal((K, proprio_dim)).astype(np.float32) if proprio_dim else None,
    )


def make_weights(
    rng: np.random.Generator, *, run: str = "test-run", nbytes: int = 400_000, version: int = 5
) -> Weights:
    n = max(1, nbytes // 4 - 40)
    return Weights(
        run_id=run,
        sender="learner",
        seq=version,
        policy_version=version,
        tensors={
            "encoder.shared.weight": rng.standard_normal(n).astype(np.float32),
            "actor.0.bias": rng.standard_normal((2, 8)).astype(np.float16),
            "step": np.asarray(12345, np.int64),
            "mask": np.asarray([True, False]),
        },
    )


def all_messages(run: str = "test-run", seed: int = 0) -> list[Message]:
    """One of each message type (two chunks: an episode's first and a middle one)."""
    rng = np.random.default_rng(seed)
    return [
        make_chunk(rng, run=run, first_step=0, proprio_dim=4),
        make_chunk(rng, run=run, seq=1, first_step=10, end=True),
        make_weights(rng, run=run),
        Progress(
            run_id=run,
            sender="learner",
            seq=2,
            policy_version=4,
            env_steps=1200,
            updates=200,
            replay_size=1200,
            replay_bytes=76_000_000,
            utd=1.0,
            policy_lag_min=0,
            policy_lag_avg=1.5,
            policy_lag_max=3,
            ingest_steps_per_s=88.5,
            updates_per_s=0.9,
            learner_waiting=False,
            learner_wait_s=12.25,
            actors_should_pause=True,
            allowed_env_steps=1300,
            init_steps_done=True,
            drops={"malformed": 2},
            done=False,
        ),
        EvalResult(
            run_id=run,
            sender="eval-all",
            seq=0,
            policy_version=4,
            env_step=1000,
            camera_set="first_person+third_person_side",
            cameras=("first_person", "third_person_side"),
            episodes=20,
            mean_return=-3.5,
            std_return=1.25,
            success_rate=0.45,
            any_success_rate=0.6,
            fail_schedule="",
            wall_s=31.0,
        ),
        Heartbeat(
            run_id=run,
            sender="actor-0",
            seq=9,
            role="actor",
            process_id="actor-0",
            pid=4242,
            status="running",
            counters={"env_steps": 500, "chunks": 50},
        ),
        ActRequest(
            run_id=run,
            sender="client-1",
            seq=0,
            frames={c: synthetic_frames(rng, 1)[0] for c in CAMERAS},
            proprio=np.zeros(4, np.float32),
            deterministic=True,
        ),
        ActReply(
            run_id=run,
            sender="policy",
            seq=0,
            action=np.asarray([0.1, -0.2, 0.3], np.float32),
            policy_version=4,
            cameras_used=("first_person",),
            error="",
        ),
        RunInfo(
            run_id=run,
            sender="learner",
            seq=0,
            code_version="60b2343cb37d",
            config=json.dumps({"run_id": run, "seed": 3, "env": {"cameras": list(CAMERAS)}}),
        ),
    ]


def key_for(msg: Message) -> str:
    """The key each message travels on (as the real processes use)."""
    run = msg.run_id
    if isinstance(msg, TransitionChunk):
        return keys.transitions_key(run, msg.sender)
    if isinstance(msg, Weights):
        return keys.weights_key(run)
    if isinstance(msg, Progress):
        return keys.progress_key(run)
    if isinstance(msg, EvalResult):
        return keys.eval_key(run, msg.camera_set)
    if isinstance(msg, Heartbeat):
        return keys.heartbeat_key(run, msg.role, msg.process_id)
    if isinstance(msg, RunInfo):
        return keys.config_key(run)
    return keys.policy_act_key(run)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b))
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_equal(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def messages_equal(a: Message, b: Message) -> bool:
    """Field-by-field equality, arrays by dtype, shape and value."""
    return type(a) is type(b) and all(
        _equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
    )


@contextlib.contextmanager
def spawned(target: Callable[..., None], *args: Any, stop_after: float = 20.0) -> Iterator[Any]:
    """Run `target(*args)` in a spawned process; always gone (joined or killed) on exit."""
    p = SPAWN.Process(target=target, args=args, daemon=True)
    p.start()
    try:
        yield p
    finally:
        p.join(stop_after)
        if p.is_alive():
            p.terminate()
            p.join(3)
        if p.is_alive():
            p.kill()
            p.join(3)


def wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(step)
    return True


# ---- child processes ------------------------------------------------------------------------


def child_publish_all(port: int, run: str, seed: int, big_mb: int, done: Any, errors: Any) -> None:
    """Publish `all_messages(run, seed)` and a `big_mb` MB Weights, then wait for `done`."""
    try:
        with ZenohTransport(connect_settings(port)) as t:
            msgs = all_messages(run, seed)
            if big_mb:
                msgs.append(make_weights(np.random.default_rng(seed), run=run, nbytes=big_mb << 20))
            for m in msgs:
                key = key_for(m)
                if not t.wait_for_subscribers(key, 15.0):
                    raise RuntimeError(f"no subscriber for {key}")
                t.publish(key, encode(m))
            done.wait(30.0)
    except Exception as e:
        errors.put(repr(e))


def child_get_latest(port: int, run: str, results: Any) -> None:
    """A late joiner: query the latest weights, report (policy_version, checksum, seconds)."""
    from protocol import decode

    try:
        with ZenohTransport(connect_settings(port)) as t:
            t0 = time.perf_counter()
            payload = None
            while payload is None and time.perf_counter() - t0 < 15:  # until connected
                payload = t.get(keys.latest_weights_key(run), timeout=1.0)
                if payload is None:
                    time.sleep(0.02)
            if payload is None:
                results.put(("none", "", 0.0))
                return
            w = decode(payload, expected_run=run, expect=Weights)
            assert isinstance(w, Weights)
            results.put((w.policy_version, w.checksum, time.perf_counter() - t0))
    except Exception as e:
        results.put(("error", repr(e), 0.0))


def child_hold_token(port: int, run: str, ready: Any) -> None:
    """Declare an actor's liveliness token and wait to be killed (at most 60 s)."""
    with ZenohTransport(connect_settings(port)) as t:
        t.declare_token(keys.alive_key(run, "actor", "a0"))
        ready.set()
        time.sleep(60)


def child_publish_heartbeats(port: int, run: str, n: int, done: Any) -> None:
    """Publish `n` heartbeats with seq 0..n-1 as fast as BLOCK allows."""
    with ZenohTransport(connect_settings(port)) as t:
        key = keys.heartbeat_key(run, "actor", "a0")
        if t.wait_for_subscribers(key, 15.0):
            for i in range(n):
                hb = Heartbeat(
                    run_id=run,
                    sender="a0",
                    seq=i,
                    role="actor",
                    process_id="a0",
                    pid=os.getpid(),
                    status="running",
                )
                t.publish(key, encode(hb))
        done.wait(30.0)


def child_rogue(port: int, run: str, n_good: int, done: Any) -> None:
    """Interleave garbage with good chunks on transitions/x, and a foreign run's chunk."""
    rng = np.random.default_rng(1)
    good = [
        encode(make_chunk(rng, run=run, sender="x", seq=i, T=2, first_step=2 * i + 2))
        for i in range(n_good)
    ]
    bad = [
        b"",
        b"garbage",
        b"MVD\x01" + os.urandom(64),
        b"MVD\x63" + good[0][4:],  # unknown type tag
        good[0][: len(good[0]) // 2],  # truncated
        encode(make_chunk(rng, run="other-run", sender="x", T=2, first_step=2)),
        os.urandom(5000),
    ]
    with ZenohTransport(connect_settings(port)) as t:
        key = keys.transitions_key(run, "x")
        if t.wait_for_subscribers(key, 15.0):
            for i, g in enumerate(good):
                t.publish(key, bad[i % len(bad)])
                t.publish(key, g)
        done.wait(30.0)
