"""Learning check: does the update still learn? Single-camera SAC-AE on Panda Reach at the
paper's size, one process, a time budget.

    MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000 \\
        .venv/bin/python benchmarks/learn_check.py [--minutes 30] [--render paper|fast]
        [--out runs/learn_check] [--seed 0] [--eval-episodes 5] [--set agent.lr=3e-4 ...]

The `panda-reach` preset (84 px, batch 128, UTD 1, 1000 uniform random initial steps, replay
100k, lr 1e-3, the paper's networks, bf16 autocast on this CPU) with `agent.method="single"`,
`agent.base="sac_ae"` on the `first_person` camera, `env.render="paper"` (the official look) by
default. The loop is the plain serial one: act (stochastic policy after the random phase), store
the step (`ReplayBuffer.add_step`), then one update per env step once `init_steps` are done.

Every 1000 env steps (`--every`) it prints and logs one row: the training episodes that ended in
the last 1000 steps (mean return, final-step success: the paper's metric) and a deterministic
evaluation of `--eval-episodes` episodes (default 5) on a separate env whose seed is the same at
every mark, so each evaluation sees the same 5 goals. The first mark (step 1000) evaluates the
untrained network: the baseline. When the budget runs out between marks a last partial row is
evaluated too (after the budget). The verdict compares the last row with the first (`verdict`:
success up by 2 of the 5 episodes, or evaluation and training returns both up by 20 %; below
1000 updates it says TOO SHORT).

Writes `<out>/learn_check.csv` (one row per mark), `<out>/summary.json` (settings, rows,
verdict) and `<out>/config.json` (the resolved RunConfig); earlier files there are replaced.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine  # noqa: E402
from mvd.agents import make_agent  # noqa: E402
from mvd.config import (  # noqa: E402
    RunConfig,
    apply_overrides,
    min_decisions_per_episode,
    preset,
    save_config,
)
from mvd.envs import make_from_config, obs_spec  # noqa: E402
from mvd.envs.core import MultiViewEnv  # noqa: E402
from mvd.replay import ReplayBuffer  # noqa: E402

COLUMNS = (
    "env_step",  # env steps so far (the random initial ones included)
    "updates",  # gradient updates so far
    "wall_s",  # seconds since the start
    "train_episodes",  # training episodes that ended since the previous row
    "train_return",  # their mean return
    "train_success",  # their final-step success rate
    "eval_episodes",
    "eval_return",  # deterministic policy, mean return
    "eval_success",  # final-step success rate
    "eval_any_success",  # success at any step
    "eval_s",  # seconds the evaluation took
    "updates_per_s",  # since the previous row
    "env_steps_per_s",
    "critic_loss",  # of the last updates before the row (actor_loss, alpha: the last actor step)
    "actor_loss",
    "alpha",
    "recon_loss",
)
EVAL_SEED_OFFSET = 10**6


def check_config(render: str, seed: int, overrides: dict[str, str]) -> RunConfig:
    cfg = preset(
        "panda-reach",
        run_id="learn_check",
        seed=seed,
        env={"cameras": ("first_person",), "render": render},
        agent={"method": "single", "base": "sac_ae"},
        evaluator={"camera_sets": ("all",)},
    )
    return apply_overrides(cfg, overrides) if overrides else cfg


def evaluate(agent: Any, cfg: RunConfig, episodes: int) -> dict[str, float]:
    """`episodes` deterministic episodes on a fresh env with a fixed seed (the same goals at
    every call)."""
    env = make_from_config(cfg.env, seed=cfg.seed + EVAL_SEED_OFFSET, task_seed=cfg.seed)
    t0 = time.monotonic()
    returns, success, any_success = [], [], []
    try:
        for _ in range(episodes):
            obs, info = env.reset()
            ret, done = 0.0, False
            while not done:
                action = agent.act(obs, obs.get("proprio"), deterministic=True)
                obs, reward, terminated, truncated, info = env.step(action)
                ret += reward
                done = terminated or truncated
            returns.append(ret)
            success.append(bool(info["is_success"]))
            any_success.append(bool(info["any_success"]))
    finally:
        env.close()
    return {
        "eval_episodes": episodes,
        "eval_return": float(np.mean(returns)),
        "eval_success": float(np.mean(success)),
        "eval_any_success": float(np.mean(any_success)),
        "eval_s": time.monotonic() - t0,
    }


def verdict(rows: list[dict[str, Any]], min_updates: int) -> str:
    """LEARNS when, from the first row (untrained policy, random-action training episodes) to
    the last, the evaluation's success rose by at least 2 episodes' worth, or both the
    evaluation's and the training episodes' mean returns rose by 20 % of the first ones' size;
    TOO SHORT below `min_updates` updates; NO PROGRESS otherwise."""
    if not rows:
        return "TOO SHORT: no evaluation (give it more minutes)"
    a, b = rows[0], rows[-1]
    # the training return of the last row where training episodes ended (a partial last row
    # may have none)
    b = {
        **b,
        "train_return": next(
            (r["train_return"] for r in reversed(rows) if r["train_episodes"]), b["train_return"]
        ),
    }
    what = (
        f"eval success {a['eval_success']:.2f} -> {b['eval_success']:.2f}, "
        f"eval return {a['eval_return']:.1f} -> {b['eval_return']:.1f}, "
        f"training return {a['train_return']:.1f} -> {b['train_return']:.1f} "
        f"(env steps {a['env_step']} -> {b['env_step']}, {b['updates']} updates)"
    )
    if b["updates"] < min_updates:
        return f"TOO SHORT ({b['updates']} < {min_updates} updates): {what}"
    success_up = b["eval_success"] - a["eval_success"] >= 2 / b["eval_episodes"] - 1e-9

    def up(key: str) -> bool:  # NaN (no episode ended in the window) compares False
        return bool(b[key] - a[key] >= 0.2 * abs(a[key]))

    if success_up or (up("eval_return") and up("train_return")):
        return f"LEARNS: {what}"
    return f"NO PROGRESS: {what}"


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in r.items()})


def run(args: argparse.Namespace) -> dict[str, Any]:
    overrides = dict(s.split("=", 1) for s in args.set)
    cfg = check_config(args.render, args.seed, overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.json")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(args.threads or cfg.agent.threads or os.cpu_count() or 1)
    env: MultiViewEnv = make_from_config(cfg.env, seed=cfg.seed, task_seed=cfg.seed)
    spec = obs_spec(env)
    agent = make_agent(cfg.agent, spec, seed=cfg.seed)
    replay = ReplayBuffer(
        spec,
        cfg.learner.replay_capacity,
        seed=cfg.seed,
        device=cfg.agent.device,
        min_episode_len=min_decisions_per_episode(cfg),
    )
    sample_rng = np.random.default_rng(cfg.seed)
    env.action_space.seed(cfg.seed)
    init_steps, batch_size, every = cfg.learner.init_steps, cfg.agent.batch_size, args.every
    utd = cfg.learner.updates_per_step

    console = Console()
    console.print(
        f"learn_check: {cfg.env.task} ({cfg.env.render} render), camera {spec.cameras[0]}, "
        f"{cfg.agent.base} / {cfg.agent.method}, batch {batch_size}, UTD {utd:g}, "
        f"init {init_steps}, replay {cfg.learner.replay_capacity:,}, lr {cfg.agent.lr:g}, "
        f"{cfg.agent.precision}, {torch.get_num_threads()} threads, {args.minutes:g} min, "
        f"eval {args.eval_episodes} episodes every {every} env steps -> {out}"
    )
    console.print(
        f"{'step':>7} {'upd':>6} {'min':>5} | {'train ep':>8} {'return':>7} {'succ':>5} "
        f"| {'eval ret':>8} {'succ':>5} | {'upd/s':>5} {'critic':>8}"
    )
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    budget_s = 60.0 * args.minutes
    step = updates = 0
    ep_return = 0.0
    episodes: list[tuple[float, bool]] = []  # (return, final success) of finished episodes
    # the last updates' stats: the actor and α step every actor_update_every updates only
    recent_stats: deque[Any] = deque(maxlen=cfg.agent.actor_update_every)
    mark = {"t": t0, "step": 0, "updates": 0, "episodes": 0}
    obs, _ = env.reset(seed=cfg.seed)

    def row() -> dict[str, Any]:
        now = time.monotonic()
        dt = max(now - mark["t"], 1e-9)
        window = episodes[int(mark["episodes"]) :]
        stats: dict[str, float] = {}
        for st in recent_stats:  # newest last: NaN (not computed) entries are left out
            stats.update(st.to_floats())
        r: dict[str, Any] = {
            "env_step": step,
            "updates": updates,
            "wall_s": now - t0,
            "train_episodes": len(window),
            "train_return": float(np.mean([e[0] for e in window])) if window else float("nan"),
            "train_success": float(np.mean([e[1] for e in window])) if window else float("nan"),
            **evaluate(agent, cfg, args.eval_episodes),
            "updates_per_s": (updates - mark["updates"]) / dt,
            "env_steps_per_s": (step - mark["step"]) / dt,
            **{k: stats.get(k, float("nan")) for k in ("critic_loss", "actor_loss", "alpha")},
            "recon_loss": stats.get("recon_loss", float("nan")),
        }
        mark.update(t=time.monotonic(), step=step, updates=updates, episodes=len(episodes))
        rows.append(r)
        write_csv(out / "learn_check.csv", rows)
        console.print(
            f"{step:>7} {updates:>6} {r['wall_s'] / 60:>5.1f} | {r['train_episodes']:>8} "
            f"{r['train_return']:>7.1f} {r['train_success']:>5.2f} | {r['eval_return']:>8.1f} "
            f"{r['eval_success']:>5.2f} | {r['updates_per_s']:>5.2f} "
            f"{r.get('critic_loss', float('nan')):>8.4f}"
        )
        return r

    bar = Progress(
        TextColumn("[bold]learn_check[/] {task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}% of {task.total:.0f} s"),
        TimeElapsedColumn(),
        console=console,
        disable=args.no_bar,
    )
    with bar:
        task = bar.add_task("", total=budget_s)
        while time.monotonic() - t0 < budget_s and step < args.max_steps:
            if step < init_steps:
                action = env.action_space.sample().astype(np.float32)
            else:
                action = agent.act(obs, obs.get("proprio"), deterministic=False)
            next_obs, reward, terminated, truncated, info = env.step(action)
            replay.add_step("env", obs, action, reward, terminated, truncated, next_obs)
            ep_return += reward
            step += 1
            if terminated or truncated:
                episodes.append((ep_return, bool(info["is_success"])))
                ep_return = 0.0
                obs, _ = env.reset()
            else:
                obs = next_obs
            # UTD after the random phase, as the cluster's rate limiter: ratio * (steps - init)
            target = int(utd * (step - init_steps) + 1e-9) if step > init_steps else 0
            while updates < target and len(replay) >= batch_size:
                recent_stats.append(agent.update(replay.sample(batch_size, sample_rng)))
                updates += 1
            if step % every == 0:
                row()
            elapsed = time.monotonic() - t0
            bar.update(
                task,
                completed=min(elapsed, budget_s),
                description=f"{step} env steps, {updates} updates",
            )
    if step % every:  # the budget ran out between two marks
        row()
    env.close()
    result = {
        "verdict": verdict(rows, min_updates=every),
        "settings": {
            "minutes": args.minutes,
            "every": every,
            "eval_episodes": args.eval_episodes,
            "overrides": overrides,
            "render": cfg.env.render,
            "camera": spec.cameras[0],
            "threads": torch.get_num_threads(),
        },
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "wall_s": time.monotonic() - t0,
        "env_steps": step,
        "updates": updates,
        "rows": rows,
        "config": cfg.to_dict(),
    }
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"[bold]{result['verdict']}[/]")
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="wall-clock budget")
    ap.add_argument("--render", choices=("paper", "fast"), default="paper")
    ap.add_argument("--out", default=str(ROOT / "runs" / "learn_check"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=1000, help="env steps between rows")
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=10**9, help="stop early at this many")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    ap.add_argument(
        "--threads", type=int, default=0, help="torch threads (0: agent.threads, 0 = all cores)"
    )
    ap.add_argument("--no-bar", action="store_true", help="no progress bar (logs, CI)")
    run(ap.parse_args())


if __name__ == "__main__":
    main()
