"""Replay buffer speed and memory: ingest of 10-step chunks, sample latency, allocated bytes.

Run: .venv/bin/python benchmarks/bench_replay.py [--capacity 20000] [--no-write]

3 cameras at 84x84, action dim 4. Ingest and sampling use a buffer of `--capacity` transitions
(default 20k, ~1.3 GB resident once full) filled past capacity, so evictions are included.
Memory is reported for capacity 100k: the frame pool is allocated with np.zeros (lazy on Linux),
so the benchmark reports the allocated bytes and the resident growth without touching them.
The table replaces the "## Replay (mvd/replay.py)" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import ctypes
import datetime as dt
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from mvd.replay import ReplayBuffer
from mvd.types import ObsSpec

CAMS = ("first_person", "third_person_front", "third_person_side")
SIDE = 84
SECTION = "## Replay (mvd/replay.py)"


def make_spec(frame_stack: int) -> ObsSpec:
    return ObsSpec(cameras=CAMS, image_shape=(3 * frame_stack, SIDE, SIDE), action_dim=4)


def make_chunks(n_actors: int, episode_len: int, chunk: int, rng: np.random.Generator) -> list:
    """One episode of chunks per actor (random pixels), replayed with new episode ids."""
    out = []
    for a in range(n_actors):
        eps = []
        for first in range(0, episode_len, chunk):
            T = min(chunk, episode_len - first)
            K = T + 1 if first == 0 else T
            done = np.zeros(T, bool)
            done[-1] = first + T == episode_len
            eps.append(
                dict(
                    stream=f"actor{a}",
                    first_step=first,
                    frames={c: rng.integers(0, 256, (K, 3, SIDE, SIDE), np.uint8) for c in CAMS},
                    actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
                    rewards=rng.normal(size=T).astype(np.float32),
                    terminated=np.zeros(T, bool),
                    truncated=done,
                )
            )
        out.append(eps)
    return out


def fill(buf: ReplayBuffer, steps: int, chunks: list) -> tuple[float, int]:
    """Interleave the actors' chunks until `steps` transitions were added; (seconds, steps)."""
    added, episode, t0 = 0, 0, time.perf_counter()
    while added < steps:
        for i in range(len(chunks[0])):
            for eps in chunks:
                added += buf.add_chunk(episode_id=episode, **eps[i])
        episode += 1
    return time.perf_counter() - t0, added


def sample_ms(buf: ReplayBuffer, batch: int, reps: int) -> tuple[float, float]:
    g = np.random.default_rng(0)
    buf.sample(batch, g)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        buf.sample(batch, g)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), 1e3 * float(np.percentile(times, 95))


def _ms(med: float, p95: float) -> str:
    return f"{med:.2f} ms median, {p95:.2f} ms p95 (obs + next_obs, 3 cams)"


def set_malloc_like_makefile() -> bool:
    """mallopt(M_MMAP_MAX, 0) and a huge M_TRIM_THRESHOLD, as the Makefile's env vars do."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 10**9))


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def machine() -> str:
    model = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{os.cpu_count()} cores, {model}, no GPU used (numpy {np.__version__})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capacity", type=int, default=20_000)
    ap.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    chunks = make_chunks(n_actors=2, episode_len=50, chunk=10, rng=rng)
    rows: list[tuple[str, str]] = []

    bufs = {}
    for f in (1, 3):
        buf = ReplayBuffer(make_spec(f), capacity=args.capacity)
        fill(buf, args.capacity, chunks)  # warm: every frame page becomes resident
        secs, steps = fill(buf, args.capacity, chunks)  # steady state: each add evicts
        rows.append(
            (
                f"ingest, 10-step chunks, 2 interleaved actors, frame stack {f}",
                f"{steps / secs:,.0f} steps/s ({1e6 * secs / steps * 10:.0f} µs per chunk)",
            )
        )
        bufs[f] = buf
    # A batch is fresh memory (tens of MB at frame stack 3). With glibc's default settings such
    # blocks come from mmap or are trimmed back to the OS, so every sample page-faults them in;
    # the Makefile exports MALLOC_MMAP_MAX_=0 and a huge MALLOC_TRIM_THRESHOLD_ against that.
    tuned = "MALLOC_MMAP_MAX_" in os.environ
    for label in ["glibc malloc tuned as the Makefile does" if tuned else "glibc malloc defaults"]:
        for f, buf in bufs.items():
            med, p95 = sample_ms(buf, 128, reps=200)
            rows.append((f"sample batch 128, frame stack {f}, {label}", _ms(med, p95)))
    if not tuned and set_malloc_like_makefile():
        for f, buf in bufs.items():
            med, p95 = sample_ms(buf, 128, reps=200)
            label = "malloc tuned as the Makefile does"
            rows.append((f"sample batch 128, frame stack {f}, {label}", _ms(med, p95)))
    del bufs, buf

    # add_step: the serial loop's path, one transition at a time (stacked env obs)
    buf = ReplayBuffer(make_spec(3), capacity=args.capacity)
    pool = [{c: rng.integers(0, 256, (9, SIDE, SIDE), np.uint8) for c in CAMS} for _ in range(51)]
    action = np.zeros(4, np.float32)
    n, t0 = 5000, time.perf_counter()
    for j in range(n):
        obs, nxt = pool[j % 51], pool[(j + 1) % 51]
        buf.add_step("serial", obs, action, 0.0, False, j % 50 == 49, nxt)
    secs = time.perf_counter() - t0
    rows.append(("add_step (serial loop), frame stack 3", f"{n / secs:,.0f} steps/s"))
    del buf

    before = rss_mb()
    big = ReplayBuffer(make_spec(1), capacity=100_000)
    grown = rss_mb() - before
    frames_only = len(CAMS) * 3 * SIDE * SIDE * 100_000
    rows.append(
        (
            "memory, capacity 100k, 3 cams 84x84, frame stack 1 or 3",
            f"{big.nbytes:,} B allocated ({big.nbytes / 2**30:.2f} GiB; "
            f"{big.nbytes / frames_only:.3f} x the frames of 100k obs; "
            f"frame pool {big.frame_capacity:,} slots); resident growth at construction "
            f"{grown:.0f} MB (lazy)",
        )
    )
    del big

    cmd = ".venv/bin/python benchmarks/bench_replay.py"
    if args.capacity != 20_000:
        cmd += f" --capacity {args.capacity}"
    today = dt.datetime.now(dt.UTC).date().isoformat()
    lines = [
        SECTION,
        "",
        f"Command: `{cmd}`. Machine: {machine()}. Date: {today}.",
        f"Ingest and sampling on a buffer of {args.capacity:,} transitions filled past capacity "
        "(steady state, FIFO eviction included); random uint8 pixels, 50-step episodes.",
        "",
        "| what | result |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rows),
        "",
        f"Peak resident set of the whole benchmark: "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section(Path(__file__).resolve().parents[1] / "BENCHMARKS.md", text)


def write_section(path: Path, text: str) -> None:
    """Replace (or append) this benchmark's section, leaving the other sections as they are."""
    old = path.read_text() if path.exists() else "# Benchmarks\n\n"
    start = old.find(SECTION + "\n")
    if start < 0:
        new = old.rstrip("\n") + "\n\n" + text
    else:
        end = old.find("\n## ", start + len(SECTION))
        new = old[:start] + text + ("" if end < 0 else old[end + 1 :])
    path.write_text(new)


if __name__ == "__main__":
    main()
