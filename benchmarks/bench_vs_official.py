"""The official MVD code's Panda update beside ours, in one run (issue 31: the ratio to quote).

    # a checkout of uoe-agents/MVD (not vendored: nothing of it is committed here)
    .venv/bin/python benchmarks/bench_vs_official.py --official /path/to/MVD [--threads 2]
        [--cycles 3] [--size 84] [--write-md]

Both updates on random batches of 128 (3 cameras, 84 px unless --size, frame stack 1), fp32,
the launcher's malloc settings and passive OpenMP (set here before torch loads), the same
torch threads: the official `SAC.update` as its `configs/panda_reach_sac_mvd.sh` builds it
(SAC + decoder + MVD, its argument defaults otherwise) fed by a stand-in replay buffer, and
our `Agent.update` of the `panda-reach` preset. Each case is a fresh agent in this process;
the two alternate cycle by cycle (an odd/even pair of updates each: actor, targets and MVD run
every 2nd update in both), after one warm-up cycle each, and each reports the median cycle.
The official code imports cv2 and pybullet at module level for its envs; a missing cv2 is
stubbed (no env is built). Results: benchmarks/results/vs_official.json.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import sys
import time
import types
from pathlib import Path
from typing import Any

_TUNED = {
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": "100000000000",
    "OMP_WAIT_POLICY": "PASSIVE",
}
if any(k not in os.environ for k in _TUNED):  # glibc's malloc reads them at process start:
    os.execve(sys.executable, [sys.executable, *sys.argv], {**_TUNED, **os.environ})

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_section  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "vs_official.json"
SECTION = "## Against the official update, one run (benchmarks/bench_vs_official.py, issue 31)"
CAMERAS = ("first_person", "third_person_front", "third_person_side")
PANDA_MVD_FLAGS = [
    "--algorithm",
    "sac",
    "--domain_name",
    "Panda",
    "--task_name",
    "PandaReachDense-v3",
    "--image_reconstruction_loss",
    "True",
    "--action_repeat",
    "1",
    "--cameras",
    *CAMERAS,
    "--frame_stack",
    "1",
    "--feature_dim",
    "50",
    "--multi_view_disentanglement",
    "True",
    "--device",
    "cpu",
]


class _Replay:
    """What the official update samples: float obs stacked over cameras on the channel axis."""

    def __init__(self, size: int, batch: int, action_dim: int) -> None:
        g = torch.Generator().manual_seed(0)
        shape = (batch, 3 * len(CAMERAS), size, size)
        self.out = (
            torch.randint(0, 256, shape, generator=g).float(),
            torch.rand(batch, action_dim, generator=g) * 2 - 1,
            torch.rand(batch, 1, generator=g) - 1,
            torch.randint(0, 256, shape, generator=g).float(),
            torch.ones(batch, 1),
            None,
            None,
        )

    def sample(self, batch_size: int) -> tuple[Any, ...]:
        return self.out


class _Logger:
    """Takes any of the official logger's calls (log, log_histogram, ...) and drops them."""

    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


def official_case(path: Path, size: int, batch: int) -> Any:
    """A callable running one official update (its step counter advancing)."""
    sys.path.insert(0, str(path))
    if "cv2" not in sys.modules:
        try:
            import cv2  # noqa: F401
        except ImportError:
            sys.modules["cv2"] = types.ModuleType("cv2")  # its envs' image code: not used here
    saved = sys.argv
    sys.argv = ["train.py", *PANDA_MVD_FLAGS, "--image_size", str(size), "--batch_size", str(batch)]
    try:
        from arguments import parse_args

        cfg = parse_args()
    finally:
        sys.argv = saved
    import algorithms

    action_dim = 3
    obs_shape = (3 * len(CAMERAS), size, size)
    agent = algorithms.make_agent(obs_shape, (action_dim,), [-1.0, 1.0], cfg)
    replay, logger = _Replay(size, batch, action_dim), _Logger()
    step = [1]  # its training loop's steps start past 0 (step 0 would log histograms)

    def update() -> None:
        agent.update(replay, logger, step[0])
        step[0] += 1

    return update


def ours_case(size: int, batch: int, threads: int) -> Any:
    from mvd.agents import make_agent
    from mvd.config import preset
    from mvd.envs import obs_spec_of
    from mvd.types import random_batch

    cfg = preset(
        "panda-reach", env={"image_size": size}, agent={"batch_size": batch, "threads": threads}
    )
    spec = obs_spec_of(cfg.env)
    agent = make_agent(cfg.agent, spec, seed=0)
    data = random_batch(spec, batch, 0, reward_shift=-1.0)
    return lambda: agent.update(data)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--official", type=Path, required=True, help="a checkout of uoe-agents/MVD")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--write-md", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    np.random.seed(0)
    cases = {
        "official": official_case(args.official, args.size, args.batch),
        "ours": ours_case(args.size, args.batch, args.threads),
    }
    times: dict[str, list[float]] = {k: [] for k in cases}
    for update in cases.values():  # warm-up cycle
        update()
        update()
    for c in range(args.cycles):
        for k, update in cases.items():
            t0 = time.perf_counter()
            update()
            update()
            times[k].append((time.perf_counter() - t0) / 2)
            print(f"cycle {c + 1}: {k} {times[k][-1]:.2f} s/update", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = med["official"] / med["ours"]
    when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    info = {
        "when": when,
        "machine": machine(),
        "threads": args.threads,
        "size": args.size,
        "batch": args.batch,
        "s_per_update": times,
        "median": med,
        "ratio": ratio,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(info, indent=1) + "\n")
    text = "\n".join(
        [
            SECTION,
            "",
            f"`benchmarks/bench_vs_official.py --official <uoe-agents/MVD checkout> --threads "
            f"{args.threads} --cycles {args.cycles} --size {args.size}` ({when}; "
            f"{info['machine']}; torch {torch.__version__}, fp32, tuned malloc, passive OpenMP). "
            f"Panda SAC + decoder + MVD, 3 cameras {args.size} px, batch {args.batch}, s per "
            f"update (median of "
            f"{args.cycles} odd/even cycles, the two alternating):",
            "",
            "| update | s / update | cycles |",
            "|---|---|---|",
            *(f"| {k} | {med[k]:.2f} | {', '.join(f'{t:.2f}' for t in times[k])} |" for k in cases),
            "",
            f"Ours is **{ratio:.2f}x** the official update's speed here.",
            "",
        ]
    )
    print(text)
    if args.write_md:
        write_section(ROOT / "BENCHMARKS.md", SECTION, text)


if __name__ == "__main__":
    main()
