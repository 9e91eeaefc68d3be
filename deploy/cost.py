"""What a run will cost, said before it starts (issue 32): `up`, `sweep` and `study run` print
the env steps and the time the learner's updates take on this machine.

The design in full: docs/design/deploy.cost.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from deploy.supervisor import CHILD_ENV
from mvd.config import RunConfig, save_config, train_cameras
from mvd.hardware import cpu_model

PACE_CACHE = "pace.json"
PROBE_MIN_UPDATES = 20_000
"""Below this many updates a run is cheap whatever the machine: no probe (a probe costs seconds
to a minute, the run may cost less)."""
NO_ESTIMATE_ENV = "MVD_NO_ESTIMATE"
WARMUP, TIMED = 1, 2
"""Updates of a probe: one to warm up (allocations, oneDNN primitives), then two timed."""


def cache_path() -> Path:
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "mvd-cluster" / PACE_CACHE


def updates_of(cfg: RunConfig, from_steps: int = 0) -> int:
    """The updates between env step `from_steps` and the run's budget (the rate limiter's
    target: updates_per_step per env step after the initial random steps)."""
    start = max(from_steps, cfg.learner.init_steps)
    return max(0, round((cfg.total_steps - start) * cfg.learner.updates_per_step))


def _key(cfg: RunConfig) -> str:
    from mvd.golden import code_version

    a = cfg.agent
    return json.dumps(
        {
            "cpu": cpu_model(),
            "code_version": code_version(),
            "task": cfg.env.task,
            "image_size": cfg.env.image_size,
            "cameras": len(train_cameras(cfg)),  # not names
            "frame_stack": cfg.env.frame_stack,
            "method": a.method,
            "base": a.base,
            "batch_size": a.batch_size,
            "hidden_dim": a.hidden_dim,
            "feature_dim": a.feature_dim,
            "num_filters": a.num_filters,
            "threads": a.threads,
            "precision": a.precision,
            "device": a.device,
        },
        sort_keys=True,
    )


def _read_cache() -> dict[str, float]:
    try:
        data = json.loads(cache_path().read_text())
        return {str(k): float(v) for k, v in data.items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def measure_update(cfg: RunConfig, work_dir: Path) -> float:
    """Seconds per update of `cfg`'s agent in a fresh interpreter with the learner's env."""
    work_dir.mkdir(parents=True, exist_ok=True)
    path = work_dir / "pace-config.json"
    save_config(cfg, path)
    # the environment `up` gives its learner (tuned malloc, passive OpenMP, its thread count)
    env = {**os.environ, **CHILD_ENV, "OMP_NUM_THREADS": str(max(cfg.agent.threads, 1))}
    code = f"from deploy.cost import _probe; _probe({str(path)!r})"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"the pace probe failed: {out.stderr.strip().splitlines()[-1:]}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["s_per_update"])


def _probe(config_path: str) -> None:
    """The subprocess: WARMUP then TIMED updates of the config's agent; prints JSON."""
    import torch

    from mvd.agents import make_agent
    from mvd.config import RunConfig
    from mvd.envs import obs_spec_of
    from mvd.types import random_batch

    cfg = RunConfig.from_dict(json.loads(Path(config_path).read_text()))
    if cfg.agent.threads:
        torch.set_num_threads(cfg.agent.threads)
    spec = obs_spec_of(cfg.env)
    agent = make_agent(cfg.agent, spec, seed=0)
    batch = random_batch(spec, cfg.agent.batch_size, 0, reward_shift=-1.0)
    for _ in range(WARMUP):
        agent.update(batch)
    t0 = time.perf_counter()
    for _ in range(TIMED):
        agent.update(batch)
    print(json.dumps({"s_per_update": (time.perf_counter() - t0) / TIMED}), flush=True)


def seconds_per_update(cfg: RunConfig, *, measure: bool = True) -> tuple[float | None, bool]:
    """(this machine's seconds per update of `cfg`, whether it came from the cache); None when
    not cached and `measure` is off."""
    key = _key(cfg)
    cache = _read_cache()
    if key in cache:
        return cache[key], True
    if not measure:
        return None, False
    with tempfile.TemporaryDirectory(prefix="mvd-pace-") as tmp:
        s = measure_update(cfg, Path(tmp))
    cache[key] = s
    path = cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = path.with_suffix(f".{os.getpid()}.tmp")
    tmp_path.write_text(json.dumps(cache, indent=1) + "\n")
    os.replace(tmp_path, path)
    return s, False


@dataclass(frozen=True)
class Estimate:
    env_steps: int
    updates: int
    s_per_update: float | None
    cached: bool

    @property
    def hours(self) -> float | None:
        return None if self.s_per_update is None else self.updates * self.s_per_update / 3600

    def line(self, what: str) -> str:
        steps = f"{what}: {self.env_steps:,} env steps, {self.updates:,} updates"
        if self.s_per_update is None:
            return steps
        how = "measured once for this CPU and cached" if self.cached else "measured just now"
        return (
            f"{steps}; the updates alone take {duration(self.hours or 0.0)} on this machine "
            f"({self.s_per_update:.2f} s each, {how}; rendering and evaluation come on "
            "top)"
        )


def estimate(cfg: RunConfig, from_steps: int = 0, *, say: object = None) -> Estimate:
    """The cost of `cfg`'s run from env step `from_steps`. `say(line)`: told before a probe."""
    updates = updates_of(cfg, from_steps)
    steps = max(0, cfg.total_steps - from_steps)
    probe = updates >= PROBE_MIN_UPDATES and os.environ.get(NO_ESTIMATE_ENV, "") in ("", "0")
    if not probe:
        return Estimate(steps, updates, None, False)
    s, cached = seconds_per_update(cfg, measure=False)
    if s is None:
        if callable(say):
            say(
                "measuring this run's update on this machine (once per CPU: seconds to a minute; "
                f"{NO_ESTIMATE_ENV}=1 skips it)"
            )
        try:
            s, cached = seconds_per_update(cfg)
        except (RuntimeError, OSError) as e:
            if callable(say):
                say(f"no estimate: {e}")
            return Estimate(steps, updates, None, False)
    return Estimate(steps, updates, s, cached)


def total_line(what: str, runs: list[tuple[RunConfig, int]], *, say: object = None) -> str:
    """One line for several runs (a sweep, a study): their env steps and updates, and the
    updates' time where every run's update could be measured (one probe per update shape)."""
    parts = [estimate(cfg, from_steps, say=say) for cfg, from_steps in runs]
    steps = sum(p.env_steps for p in parts)
    updates = sum(p.updates for p in parts)
    line = f"{what}: {len(parts)} runs to go, {steps:,} env steps, {updates:,} updates"
    timed = [p for p in parts if p.hours is not None]
    if timed:
        hours = sum(p.hours or 0.0 for p in timed)
        cover = "" if len(timed) == len(parts) else f" (of {len(timed)} runs measured)"
        line += (
            f"; the updates alone take {duration(hours)} on this machine{cover}, one run at "
            "a time (rendering and evaluation come on top)"
        )
    return line


def duration(hours: float) -> str:
    """3.2 days, 5.4 h, 12 min."""
    if hours >= 48:
        return f"{hours / 24:.1f} days"
    if hours >= 1:
        return f"{hours:.1f} h"
    return f"{max(1, round(hours * 60))} min"


def wall_time(seconds: float) -> str:
    """`duration` for a job of seconds: 8 s under 90 s, else 2 min, 5.4 h."""
    if seconds < 90:
        return f"{max(1, round(seconds))} s"
    return duration(seconds / 3600)


__all__ = [
    "Estimate",
    "cache_path",
    "duration",
    "estimate",
    "seconds_per_update",
    "total_line",
    "updates_of",
    "wall_time",
]
