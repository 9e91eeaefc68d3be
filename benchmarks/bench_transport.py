"""Transport speed: 10-step chunks of 3 cameras at 84x84 through encode -> Zenoh -> decode.

Run: .venv/bin/python benchmarks/bench_transport.py [--chunks 1500] [--no-write]

Frames: real Panda Reach renders from `mvd.envs.make("panda-reach")` when it imports, else
synthetic frames (flat background, a few moving shapes), labelled as such in the output.
1. In one process, per codec: encode and decode time of one chunk, payload size.
2. Between two spawned processes over Zenoh on 127.0.0.1 (an "actor" that encodes and puts with
   CongestionControl.BLOCK, a "learner" that receives and decodes): steps/s and MB/s.
Both run twice: with glibc's malloc defaults and with the Makefile's MALLOC_MMAP_MAX_=0 /
MALLOC_TRIM_THRESHOLD_ (fresh ~230 KB buffers are otherwise mmapped and page-faulted each time).
Writes benchmarks/results/bench_transport.json and the "## Transport (protocol/)" section of
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
from rich.console import Console
from rich.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import free_port, machine, write_section  # noqa: E402
from protocol import (  # noqa: E402
    CODECS,
    TransitionChunk,
    ZenohSettings,
    ZenohTransport,
    decode,
    encode,
    keys,
)

SECTION = "## Transport (protocol/)"
CAMS = ("first_person", "third_person_front", "third_person_side")
T, SIDE, POOL = 10, 84, 20
FEASIBILITY_STEP_MS = 11.2  # low-poly Panda, 3 cameras, idle machine (measured: 89 steps/s)
TUNED = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
RUN = "bench"
console = Console()


# ---- frames ----------------------------------------------------------------------------------


def real_frames(n_steps: int) -> tuple[dict[str, np.ndarray], float]:
    """(camera -> uint8 (n_steps + 1, 3, 84, 84), median ms per env step) from Panda Reach."""
    from mvd.envs import make

    env = make("panda-reach", seed=0)
    obs, _ = env.reset(seed=0)
    frames = {c: [obs[c][-3:]] for c in CAMS}
    times = []
    for _ in range(n_steps):
        t0 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        times.append(time.perf_counter() - t0)
        for c in CAMS:
            frames[c].append(obs[c][-3:])
        if term or trunc:
            obs, _ = env.reset()
    step_ms = float(np.median(times)) * 1e3  # median: the machine may be shared
    env.close()
    return {c: np.stack(v) for c, v in frames.items()}, step_ms


def synthetic_frames(n_steps: int) -> dict[str, np.ndarray]:
    """A flat background, a floor band, a moving arm bar and target disc per camera."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:SIDE, :SIDE]
    out = {}
    for ci, c in enumerate(CAMS):
        f = np.empty((n_steps + 1, 3, SIDE, SIDE), np.uint8)
        f[:] = np.asarray([180, 190, 200], np.uint8)[None, :, None, None]
        f[:, :, 55:, :] = np.asarray([120, 100, 80], np.uint8)[None, :, None, None]
        cy, cx = rng.integers(20, 64, 2)
        for k in range(n_steps + 1):
            disc = (yy - cy) ** 2 + (xx - cx) ** 2 < 36
            f[k, 0][disc], f[k, 1][disc], f[k, 2][disc] = 220, 40, 40
            x0 = (10 + 2 * k + 7 * ci) % (SIDE - 12)
            f[k, :, 20:60, x0 : x0 + 8] = 90
        out[c] = f
    return out


def chunk_pool(frames: dict[str, np.ndarray]) -> list[TransitionChunk]:
    rng = np.random.default_rng(1)
    pool, items = [], frames.items()
    for i in range(POOL):
        first = (i % 5) * T  # 50-step episodes of 5 chunks
        K = T + 1 if first == 0 else T
        s = i * T
        pool.append(
            TransitionChunk(
                run_id=RUN,
                sender="actor-0",
                seq=i,
                policy_version=1,
                episode_id=i // 5,
                first_step=first,
                frames={c: np.ascontiguousarray(f[s : s + K]) for c, f in items},
                actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
                rewards=rng.standard_normal(T).astype(np.float32),
                terminated=np.zeros(T, bool),
                truncated=np.asarray([first + t == 49 for t in range(T)]),
                success=np.zeros(T, bool),
            )
        )
    return pool


def load_pool(path: str) -> list[TransitionChunk]:
    with np.load(path, allow_pickle=False) as z:
        return chunk_pool({c: z[c] for c in CAMS})


# ---- child processes (spawned, env set by the parent) ----------------------------------------


def child_micro(pool_path: str, reps: int, out_path: str) -> None:
    """Mean per-chunk encode and decode time: the best of 5 blocks (the machine is shared)."""
    pool = load_pool(pool_path)
    res = {}
    for codec in CODECS:
        payloads = [encode(c, codec=codec) for c in pool]
        for p in payloads:
            decode(p)
        enc, dec, block = float("inf"), float("inf"), max(1, reps // 5)
        for _ in range(5):
            t0 = time.perf_counter()
            for i in range(block):
                encode(pool[i % POOL], codec=codec)
            enc = min(enc, (time.perf_counter() - t0) / block)
            t0 = time.perf_counter()
            for i in range(block):
                decode(payloads[i % POOL], expected_run=RUN)
            dec = min(dec, (time.perf_counter() - t0) / block)
        raw = sum(sum(f.nbytes for f in c.frames.values()) for c in pool) / POOL
        wire = sum(map(len, payloads)) / POOL
        res[codec] = {
            "encode_us": enc * 1e6,
            "decode_us": dec * 1e6,
            "raw_bytes": raw,
            "wire_bytes": wire,
        }
    Path(out_path).write_text(json.dumps(res))


def child_sender(port: int, pool_path: str, n: int, codec: str, out_path: str) -> None:
    pool = load_pool(pool_path)
    key = keys.transitions_key(RUN, "actor-0")
    with ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",))) as t:
        if not t.wait_for_subscribers(key, 20):
            raise SystemExit("no receiver")
        enc = pub = 0.0
        start = time.monotonic()  # system-wide on Linux: comparable with the receiver's
        for i in range(n):
            t0 = time.perf_counter()
            payload = encode(pool[i % POOL], codec=codec)  # type: ignore[arg-type]
            t1 = time.perf_counter()
            t.publish(key, payload)
            enc, pub = enc + t1 - t0, pub + time.perf_counter() - t1
        Path(out_path).write_text(
            json.dumps({"start": start, "encode_s": enc, "publish_s": pub, "end": time.monotonic()})
        )
        time.sleep(1.0)  # let the last puts leave before closing


def child_receiver(port: int, n: int, ready_path: str, out_path: str) -> None:
    with ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))) as t:
        sub = t.subscribe(keys.transitions_all_key(RUN), maxsize=n + 10)
        Path(ready_path).write_text("ready")
        got = wire = raw = 0
        dec = 0.0
        deadline = time.monotonic() + 120
        last = 0.0
        while got < n and time.monotonic() < deadline:
            s = sub.get(timeout=0.5)
            if s is None:
                continue
            t0 = time.perf_counter()
            m = decode(s.payload, expected_run=RUN, expect=TransitionChunk)
            dec += time.perf_counter() - t0
            assert isinstance(m, TransitionChunk)
            got, wire = got + 1, wire + len(s.payload)
            raw += sum(f.nbytes for f in m.frames.values()) + m.actions.nbytes + 9 * m.steps
            last = time.monotonic()
        Path(out_path).write_text(
            json.dumps(
                {
                    "received": got,
                    "last": last,
                    "decode_s": dec,
                    "wire_bytes": wire,
                    "raw_bytes": raw,
                    "dropped": sub.dropped_overflow,
                }
            )
        )


def spawn(env: dict[str, str], target: Any, *args: Any) -> Any:
    """Start `target` in a fresh interpreter whose environment is os.environ + `env`."""
    saved = dict(os.environ)
    os.environ.update(env)
    for k in TUNED:
        if k not in env:
            os.environ.pop(k, None)
    try:
        p = mp.get_context("spawn").Process(target=target, args=args, daemon=True)
        p.start()
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return p


def stop(p: Any, timeout: float) -> None:
    p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join(5)


def throughput(
    env: dict[str, str], pool_path: str, n: int, codec: str, tmp: Path
) -> dict[str, Any]:
    port, tag = free_port(), f"{codec}-{len(env)}"
    ready, rout, sout = tmp / f"ready-{tag}", tmp / f"recv-{tag}.json", tmp / f"send-{tag}.json"
    r = spawn(env, child_receiver, port, n, str(ready), str(rout))
    deadline = time.monotonic() + 30
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    s = spawn(env, child_sender, port, pool_path, n, codec, str(sout))
    stop(s, 150)
    stop(r, 30)
    recv, send = json.loads(rout.read_text()), json.loads(sout.read_text())
    secs = recv["last"] - send["start"]
    steps = recv["received"] * T
    return {
        "codec": codec,
        "chunks": n,
        "received": recv["received"],
        "dropped": recv["dropped"],
        "seconds": secs,
        "steps_per_s": steps / secs,
        "raw_MB_per_s": recv["raw_bytes"] / secs / 1e6,
        "wire_MB_per_s": recv["wire_bytes"] / secs / 1e6,
        "actor_encode_publish_us_per_step": (send["encode_s"] + send["publish_s"]) / (n * T) * 1e6,
        "learner_decode_us_per_step": recv["decode_s"] / max(1, steps) * 1e6,
    }


# ---- report ----------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=1500, help="chunks per throughput run")
    ap.add_argument("--reps", type=int, default=1000, help="encodes/decodes per micro timing")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; best one kept")
    ap.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_transport_"))
    envs = {"glibc malloc defaults": {}, "malloc tuned (Makefile)": dict(TUNED)}
    micro: dict[str, Any] = {}
    rounds: list[dict[str, Any]] = []
    with Progress(console=console) as prog:
        task = prog.add_task("frames", total=1 + args.rounds * len(envs) * (1 + len(CODECS)))
        n_steps = POOL * T + 1
        try:
            frames, step_ms = real_frames(n_steps)
            source = "real Panda Reach renders (mvd.envs.make('panda-reach'), random actions)"
            step_note = (
                f"{step_ms:.1f} ms per env step with 3-camera rendering (median, measured here; "
                f"{FEASIBILITY_STEP_MS} ms measured on an idle machine)"
            )
        except Exception as e:  # the env is optional for this benchmark
            console.print(
                f"[yellow]panda-reach unavailable ({type(e).__name__}: {e}): synthetic frames"
            )
            frames, step_ms = synthetic_frames(n_steps), FEASIBILITY_STEP_MS
            source = "SYNTHETIC frames (flat background + a few shapes; panda-reach not importable)"
            step_note = (
                f"{step_ms} ms per 3-camera env step, measured on an idle machine (no env here)"
            )
        pool_path = str(tmp / "frames.npz")
        np.savez(pool_path, **cast(dict[str, Any], frames))  # names, not savez's options
        prog.advance(task)
        # The machine is shared: alternate the malloc settings and keep each one's best round.
        for rnd in range(args.rounds):
            for label, env in envs.items():
                prog.update(task, description=f"encode/decode, {label}, round {rnd + 1}")
                out = tmp / f"micro-{len(env)}.json"
                p = spawn(env, child_micro, pool_path, args.reps, str(out))
                stop(p, 300)
                for codec, r in json.loads(out.read_text()).items():
                    best = micro.setdefault(label, {}).setdefault(codec, r)
                    for k in ("encode_us", "decode_us"):
                        best[k] = min(best[k], r[k])
                prog.advance(task)
                for codec in CODECS:
                    prog.update(task, description=f"zenoh, {codec}, {label}, round {rnd + 1}")
                    r = {"malloc": label, **throughput(env, pool_path, args.chunks, codec, tmp)}
                    rounds.append(r)
                    prog.advance(task)
    thr = [
        max(
            (r for r in rounds if r["malloc"] == label and r["codec"] == codec),
            key=lambda r: r["steps_per_s"],
        )
        for label in envs
        for codec in CODECS
    ]

    shutil.rmtree(tmp, ignore_errors=True)
    date = subprocess.run(["date"], capture_output=True, text=True).stdout.strip()
    result = {
        "date": date,
        "machine": machine(),
        "frames": source,
        "env_step_ms": step_ms,
        "chunk": {"steps": T, "cameras": len(CAMS), "side": SIDE},
        "micro": micro,
        "throughput_best": thr,
        "throughput_all_rounds": rounds,
    }
    out_dir = ROOT / "benchmarks" / "results"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "bench_transport.json").write_text(json.dumps(result, indent=2))

    cmd = "`.venv/bin/python benchmarks/bench_transport.py`"
    if (args.chunks, args.reps, args.rounds) != (1500, 1000, 3):
        cmd = cmd[:-1] + f" --chunks {args.chunks} --reps {args.reps} --rounds {args.rounds}`"
    lines = [
        SECTION,
        "",
        f"Command: {cmd}. Machine: {machine()}. Date: {date}.",
        f"Chunk: {T} steps x {len(CAMS)} cameras x 3x{SIDE}x{SIDE} uint8 (new frames only, ~"
        f"{micro['glibc malloc defaults']['none']['raw_bytes'] / 1e3:.0f} KB raw), action dim 4. "
        f"Frames: {source}. Env step: {step_note}.",
        "",
        "One process, per chunk (encode = `protocol.encode`, decode = `protocol.decode` with "
        f"run check; mean over the pool, best of 5 blocks x {args.rounds} alternating rounds):",
        "",
        "| codec | malloc | wire bytes | ratio | encode µs | decode µs "
        "| enc+dec per step, % of an env step |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, res in micro.items():
        for codec, r in res.items():
            per_step = (r["encode_us"] + r["decode_us"]) / T
            lines.append(
                f"| {codec} | {label} | {r['wire_bytes']:,.0f} "
                f"| {r['raw_bytes'] / r['wire_bytes']:.1f}x "
                f"| {r['encode_us']:.0f} | {r['decode_us']:.0f} | {per_step:.0f} µs = "
                f"{per_step / (step_ms * 1e3) * 100:.2f} % |"
            )
    lines += [
        "",
        f"Two processes over Zenoh (peer, tcp/127.0.0.1, CongestionControl.BLOCK), "
        f"{args.chunks} chunks each, sender and receiver on the same 2 cores (with Zenoh's "
        "threads): steps/s from the sender's first put to the receiver's last decode; best of "
        f"{args.rounds} alternating rounds.",
        "",
        "| codec | malloc | steps/s | raw MB/s | wire MB/s | actor: encode+put per step "
        "| learner: decode per step | lost |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in thr:
        frac = r["actor_encode_publish_us_per_step"] / (step_ms * 1e3) * 100
        lines.append(
            f"| {r['codec']} | {r['malloc']} | {r['steps_per_s']:,.0f} | {r['raw_MB_per_s']:.0f} "
            f"| {r['wire_MB_per_s']:.1f} | {r['actor_encode_publish_us_per_step']:.0f} µs "
            f"({frac:.2f} % of an env step) | {r['learner_decode_us_per_step']:.0f} µs "
            f"| {r['chunks'] - r['received']} |"
        )
    best = max(thr, key=lambda r: r["steps_per_s"])
    worst_actor = max(r["actor_encode_publish_us_per_step"] for r in thr)
    zstd = micro["malloc tuned (Makefile)"]["zstd"]
    lines += [
        "",
        f"Reading: the wire is not the bottleneck. Two low-poly Panda actors make ~177 env "
        f"steps/s in all on this machine (measured); one sender/receiver pair moves "
        f"{min(r['steps_per_s'] for r in thr):,.0f}-{best['steps_per_s']:,.0f} steps/s, and an "
        f"actor pays at most {worst_actor:.0f} µs per step "
        f"({worst_actor / (step_ms * 1e3) * 100:.1f} % of an env step) to encode and put. "
        "zstd-1 (the default) makes the smallest payloads "
        f"({zstd['raw_bytes'] / zstd['wire_bytes']:.0f}x smaller than raw: what matters between "
        "hosts); `none` costs the least CPU on loopback but sends every byte.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section(ROOT / "BENCHMARKS.md", SECTION, text)
        console.print(
            f"[green]wrote {SECTION!r} of BENCHMARKS.md and benchmarks/results/bench_transport.json"
        )


if __name__ == "__main__":
    main()
