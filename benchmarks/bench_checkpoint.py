"""Learner checkpoints with the replay: size on disk, save and load seconds, compression ratio.

    nice -n 5 .venv/bin/python benchmarks/bench_checkpoint.py            # ~10 min, paper render
    .venv/bin/python benchmarks/bench_checkpoint.py --render fast --episodes 12 --no-write

A Panda Reach learner (the panda-reach preset, 3 cameras 84x84) with a replay of `--steps`
transitions (30,000) is checkpointed and resumed through `Learner.save_checkpoint` /
`Learner.resume`, the code path of `mvd-cluster up --run X`.

How the replay is filled: stepping 30k real steps takes too long here (paper render ~100 ms per
step), so `--episodes` distinct real episodes (default 40, 50 steps each, random actions, reset
seeds 0, 1, ...) are rendered from the env and the 30k transitions are those episodes ingested
again and again with new episode ids, as two interleaved actors sending 10-step chunks (what the
cluster's actors do). Repeats cannot inflate the compression ratio: the file compresses blocks
of `BLOCK_BYTES` (about 400 frames of one camera) independently, so zstd only ever matches
within a block, and a repeat of an episode lies `episodes` x 51 frames (2,040) away in the frame
pool. The ratio is also measured on the frames of the first `episodes` episodes alone (every
frame distinct) and reported beside the whole file's. (Actions and rewards, 0.5 MB of the 1.9 GB,
are one block each and do see the repeats: too small to matter.) `--cache FILE` keeps the rendered
episodes for another run.

Results: `benchmarks/results/checkpoint.json` and the "## Checkpoints with the replay" section
of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, cast

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_section  # noqa: E402

SECTION = "## Checkpoints with the replay (mvd/checkpoint.py)"
CHUNK = 10


def real_episodes(render: str, n: int) -> tuple[list[dict[str, Any]], float]:
    """n episodes of random actions: frames per camera (51, 3, 84, 84), actions, rewards, flags."""
    from mvd.config import preset
    from mvd.envs import make_from_config

    cfg = preset("panda-reach", env={"render": render})
    env = make_from_config(cfg.env, seed=0, task_seed=cfg.seed)
    env.action_space.seed(0)
    cams = list(env.cameras)
    episodes, t0 = [], time.perf_counter()
    for e in range(n):
        obs, _ = env.reset(seed=e)
        frames: dict[str, list[np.ndarray]] = {c: [obs[c][-3:]] for c in cams}
        actions, rewards, term, trunc = [], [], [], []
        done = False
        while not done:
            a = env.action_space.sample().astype(np.float32)
            obs, r, te, tr, _ = env.step(a)
            for c in cams:
                frames[c].append(obs[c][-3:])
            actions.append(a)
            rewards.append(r)
            term.append(te)
            trunc.append(tr)
            done = te or tr
        episodes.append(
            {
                "frames": {c: np.stack(v) for c, v in frames.items()},
                "actions": np.stack(actions),
                "rewards": np.array(rewards, np.float32),
                "terminated": np.array(term, np.bool_),
                "truncated": np.array(trunc, np.bool_),
            }
        )
        print(f"  episode {e + 1}/{n}: {len(actions)} steps", flush=True)
    env.close()
    return episodes, time.perf_counter() - t0


def episode_chunks(ep: dict[str, Any]) -> list[dict[str, Any]]:
    T = len(ep["actions"])
    out = []
    for first in range(0, T, CHUNK):
        last = min(first + CHUNK, T)
        lo = 0 if first == 0 else first + 1
        out.append(
            {
                "first_step": first,
                "frames": {c: f[lo : last + 1] for c, f in ep["frames"].items()},
                "actions": ep["actions"][first:last],
                "rewards": ep["rewards"][first:last],
                "terminated": ep["terminated"][first:last],
                "truncated": ep["truncated"][first:last],
            }
        )
    return out


def fill(replay: Any, episodes: list[dict[str, Any]], steps: int) -> int:
    """Ingest the real episodes round-robin, two actors interleaved, until `steps` transitions;
    returns how many episodes were ingested."""
    chunks = [episode_chunks(ep) for ep in episodes]
    g = 0
    queues: list[list[dict[str, Any]]] = [[], []]
    ids = [0, 0]
    while len(replay) < steps:
        for s in (0, 1):
            if not queues[s]:
                queues[s] = [dict(c, episode_id=ids[s]) for c in chunks[g % len(chunks)]]
                ids[s] += 1
                g += 1
            c = queues[s].pop(0)
            replay.add_chunk(f"actor{s}", **c)
            if len(replay) >= steps:
                break
    return g


def frames_ratio(frames: list[np.ndarray], level: int) -> float:
    """Raw / compressed bytes of the cameras' frames, cut into the checkpoint's blocks."""
    from mvd.checkpoint import write_replay

    class Count:
        n = 0

        def write(self, b: Any) -> None:
            self.n += len(b)

    out = Count()
    write_replay(out, {f"f{i}": f for i, f in enumerate(frames)}, level=level)  # type: ignore[arg-type]
    return sum(f.nbytes for f in frames) / out.n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--episodes", type=int, default=40, help="distinct real episodes rendered")
    ap.add_argument("--render", default="paper", choices=["paper", "fast"])
    ap.add_argument("--cache", type=Path, help="npz of rendered episodes (written if missing)")
    ap.add_argument("--dir", type=Path, help="folder for the checkpoints (default: a temp dir)")
    ap.add_argument("--repeat", type=int, default=3, help="saves and decodes timed (median)")
    ap.add_argument("--no-write", action="store_true", help="print, do not touch BENCHMARKS.md")
    args = ap.parse_args()

    import torch

    from learner.core import Learner
    from mvd.checkpoint import (
        LEVEL,
        read_arrays,
        read_replay,
        replay_threads,
        verify_replay,
        write_replay,
    )
    from mvd.config import preset
    from mvd.envs import obs_spec_of

    if args.cache and args.cache.exists():
        with np.load(args.cache, allow_pickle=False) as z:
            n = int(z["n"])
            episodes = [
                {
                    "frames": {
                        k.split("/", 2)[2]: z[k] for k in z.files if k.startswith(f"f/{e}/")
                    },
                    **{k: z[f"{k}/{e}"] for k in ("actions", "rewards", "terminated", "truncated")},
                }
                for e in range(n)
            ]
            render_s = float(z["render_s"])
        print(f"{n} episodes from {args.cache}")
    else:
        print(f"rendering {args.episodes} real Panda Reach episodes ({args.render} render)")
        episodes, render_s = real_episodes(args.render, args.episodes)
        if args.cache:
            flat = {"n": np.array(len(episodes)), "render_s": np.array(render_s)}
            for e, ep in enumerate(episodes):
                flat.update({f"f/{e}/{c}": v for c, v in ep["frames"].items()})
                flat.update(
                    {f"{k}/{e}": ep[k] for k in ("actions", "rewards", "terminated", "truncated")}
                )
            np.savez(args.cache, **cast(dict[str, Any], flat))  # names, not savez's options
    n_frames = sum(len(next(iter(ep["frames"].values()))) for ep in episodes)
    cams = tuple(episodes[0]["frames"])
    side = episodes[0]["frames"][cams[0]].shape[-1]

    cfg = preset(
        "panda-reach",
        env={"render": args.render},
        learner={"replay_capacity": args.steps, "keep_checkpoints": 1},
        runs_dir=tempfile.gettempdir(),
    )
    spec = obs_spec_of(cfg.env)
    assert spec.cameras == cams and spec.image_shape == (3, side, side), spec
    learner = Learner(cfg, spec)
    t0 = time.perf_counter()
    ingested = fill(learner.replay, episodes, args.steps)
    print(
        f"filled {len(learner.replay)} transitions from {ingested} episodes in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    arrays = learner.replay.state_dict(copy=False)
    raw = sum(a.nbytes for a in arrays.values())
    frames_raw = sum(a.nbytes for k, a in arrays.items() if k.startswith("frames_"))

    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench-ckpt-"))
    folder.mkdir(parents=True, exist_ok=True)
    threads = replay_threads()
    variants = []
    for level in (1, 3):
        for th in sorted({1, threads}):
            file = folder / "variant.replay"
            saves, decodes = [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                with file.open("wb") as f:
                    size, _ = write_replay(f, arrays, level=level, threads=th)
                    f.flush()
                    os.fsync(f.fileno())
                saves.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                for v in read_arrays(file, threads=th).values():
                    for _ in [v] if isinstance(v, np.ndarray) else v:
                        pass
                decodes.append(time.perf_counter() - t0)
            variants.append(
                {
                    "level": level,
                    "threads": th,
                    "bytes": size,
                    "save_s": statistics.median(saves),
                    "decode_s": statistics.median(decodes),
                    "ratio": raw / size,
                }
            )
            print(variants[-1], flush=True)
            file.unlink()

    # the real code path, at the default level and threads (the same update count each time:
    # every save replaces the previous checkpoint)
    learner.counters.updates = 1
    saves = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        pt = learner.save_checkpoint(folder)
        saves.append(time.perf_counter() - t0)
    assert pt is not None, "save_checkpoint wrote no checkpoint"
    save_s = statistics.median(saves)
    state = torch.load(pt, weights_only=True)
    replay_file = folder / state["replay"]["file"]
    t0 = time.perf_counter()
    verify_replay(pt, state)
    verify_s = time.perf_counter() - t0
    fresh = Learner(cfg, spec)
    t0 = time.perf_counter()
    assert fresh.resume(folder) == pt
    resume_s = time.perf_counter() - t0
    back = fresh.replay.state_dict(copy=False)
    assert all(np.array_equal(back[k], arrays[k]) for k in arrays), "resumed replay differs"
    # the same load again, into memory the first one made resident: what is left of resume_s
    # is the kernel faulting in the fresh frame pool (an uninterrupted learner pays that too)
    t0 = time.perf_counter()
    fresh.replay.load_state_dict(read_replay(pt, state) or {})
    reload_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    torch.load(pt, weights_only=True)
    pt_load_s = time.perf_counter() - t0

    frames = [arrays[f"frames_{i}"] for i in range(len(cams))]
    ratio_distinct = frames_ratio([f[: min(n_frames, len(f))] for f in frames], LEVEL)
    ratio_all = frames_ratio(frames, LEVEL)
    result = {
        "date": dt.date.today().isoformat(),
        "machine": machine(f"torch {torch.__version__}, zstandard, {threads} compression threads"),
        "command": "nice -n 5 .venv/bin/python benchmarks/bench_checkpoint.py"
        + ("" if args.render == "paper" else f" --render {args.render}")
        + ("" if args.episodes == 40 else f" --episodes {args.episodes}"),
        "render": args.render,
        "steps": len(learner.replay),
        "distinct_episodes": len(episodes),
        "distinct_frames_per_camera": n_frames,
        "episodes_ingested": ingested,
        "render_s": render_s,
        "cameras": list(cams),
        "raw_bytes": raw,
        "frames_raw_bytes": frames_raw,
        "replay_bytes": replay_file.stat().st_size,
        "pt_bytes": pt.stat().st_size,
        "save_s": save_s,
        "verify_s": verify_s,
        "resume_s": resume_s,
        "reload_resident_s": reload_s,
        "pt_load_s": pt_load_s,
        "ratio": raw / replay_file.stat().st_size,
        "frames_ratio_distinct": ratio_distinct,
        "frames_ratio_all": ratio_all,
        "level": LEVEL,
        "repeat": args.repeat,
        "variants": variants,
    }
    for p in folder.iterdir():
        p.unlink()
    if not args.dir:
        folder.rmdir()
    print(json.dumps(result, indent=2))
    if args.no_write:
        return
    (ROOT / "benchmarks" / "results" / "checkpoint.json").write_text(
        json.dumps(result, indent=2) + "\n"
    )
    write_section(ROOT / "BENCHMARKS.md", SECTION, section(result))
    print(f"wrote {SECTION} of BENCHMARKS.md")


def section(r: dict[str, Any]) -> str:
    mb = 1e6
    n_eps, level = r["distinct_episodes"], r["level"]
    size = {v["level"]: v["bytes"] for v in r["variants"]}
    saving = 100 * (1 - size[3] / size[1])
    rows = [
        f"| {v['level']} | {v['threads']} | {v['bytes'] / mb:,.0f} MB | {v['ratio']:.1f}x | "
        f"{v['save_s']:.1f} s | {v['decode_s']:.1f} s |"
        for v in r["variants"]
    ]
    resume = f"**{r['resume_s']:.1f} s** (of which the SHA-256 pass {r['verify_s']:.1f} s)"
    on_disk = f"**{r['replay_bytes'] / mb:,.0f} MB** ({r['ratio']:.1f}x smaller than raw)"
    lines = [
        SECTION,
        "",
        f"Command: `{r['command']}` (JSON: `benchmarks/results/checkpoint.json`).",
        f"Machine: {r['machine']}. Date: {r['date']}.",
        "The cores were shared with other sessions' jobs (load average above 2): times are",
        f"medians of {r['repeat']} (resume: one fresh learner) and vary by ~30 % between runs.",
        "Page cache warm (the load follows the save; a cold disk adds its read time).",
        "",
        f"Replay: {r['steps']:,} Panda Reach transitions, {len(r['cameras'])} cameras 84x84,",
        f'`render="{r["render"]}"`, frame stack 1. Filled from {n_eps} distinct real episodes',
        f"(random actions, 50 steps, reset seeds 0..{n_eps - 1}: "
        f"{r['distinct_frames_per_camera']:,} real frames per camera,",
        f"rendered in {r['render_s']:.0f} s), ingested as {r['episodes_ingested']} episodes"
        f" ({r['episodes_ingested'] // n_eps} times each, new episode ids) by two",
        "interleaved actors sending 10-step chunks. Blocks are compressed independently and an",
        f"episode's repeat lies {n_eps * 51:,} frames away (a block holds ~400), so repeats",
        f"cannot help zstd: frames alone compress {r['frames_ratio_all']:.2f}x over the whole",
        f"pool and {r['frames_ratio_distinct']:.2f}x over the first {n_eps} episodes only"
        " (every frame distinct).",
        "",
        "| what | result |",
        "|---|---|",
        f"| replay state, raw (frames, indices, actions, rewards, flags) | "
        f"{r['raw_bytes'] / mb:,.0f} MB |",
        f"| replay file on disk (zstd level {level}) | {on_disk} |",
        f"| learner .pt beside it (networks, Adam, counters, RNG, config) | "
        f"{r['pt_bytes'] / mb:,.1f} MB |",
        f"| `Learner.save_checkpoint` (replay + .pt, fsync, rename) | **{r['save_s']:.1f} s** |",
        f"| `Learner.resume` (SHA-256 check, decode into the replay, agent) | {resume} |",
        f"| the same replay load again, into the now resident buffer | "
        f"{r['reload_resident_s']:.1f} s |",
        f"| reading the .pt alone (policy server, saliency) | {r['pt_load_s']:.2f} s |",
        "",
        "Most of `resume` is the kernel faulting in the 2 GB frame pool that a fresh learner has",
        "just allocated (first touch; on this VM 0.2-4.5 s per GiB depending on how fragmented",
        "memory is for transparent huge pages): the second load into the resident buffer shows",
        "the decode and copy alone. An uninterrupted learner pays the same faults while ingesting.",
        "",
        "zstd level and threads, replay file only (write + fsync; decode: read and decompress",
        "every block):",
        "",
        "| level | threads | file | ratio | write | decode |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        f"Level 3 saves {saving:.1f} % of the file for a slower write: the default is level 1.",
        "Two threads do not pay on these 2 shared cores (another session's job held one); zstd",
        "releases the GIL (a Python loop beside a compressing thread kept 62 % of its speed, 84 %",
        "beside a decompressing one), so they should on a learner host with free cores (not",
        "measured here).",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
