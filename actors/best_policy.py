"""The best policy of a run, kept beside its checkpoints by the all-camera evaluator.

The design in full: docs/design/actors.best_policy.md.
"""

from __future__ import annotations

import fcntl
import logging
from collections.abc import Callable, Mapping
from pathlib import Path

from torch import Tensor

from mvd.config import RunConfig, train_cameras
from mvd.export import BEST_POLICY_FILE, Provenance, best_score, write_best_policy
from protocol.messages import EvalResult

log = logging.getLogger("mvd.evaluator")


def best_policy_path(cfg: RunConfig) -> Path:
    return Path(cfg.runs_dir) / cfg.run_id / "checkpoints" / BEST_POLICY_FILE


def counts_for_best(cfg: RunConfig, r: EvalResult) -> bool:
    """An evaluation that ranks policies: every training camera, none failing."""
    return set(r.cameras) == set(train_cameras(cfg)) and not r.fail_schedule


def beats(score: tuple[float, float], best: tuple[float, float] | None) -> bool:
    return best is None or score > best


def offer_best(
    cfg: RunConfig,
    result: EvalResult,
    tensors: Callable[[], Mapping[str, Tensor]],
    *,
    updates: int | None = None,
    path: Path | None = None,
) -> bool:
    """Store `tensors()` as the run's best policy if `result` ranks and beats the stored one;
    True when it was written."""
    if not counts_for_best(cfg, result):
        return False
    path = path or best_policy_path(cfg)
    score = (result.success_rate, result.mean_return)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.with_name(path.name + ".lock").open("a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not beats(score, best_score(path)):
                return False
            prov = Provenance(
                source="best",
                run_id=cfg.run_id,
                policy_version=result.policy_version,
                env_steps=result.env_step,
                updates=updates,
                evaluation={
                    "camera_set": result.camera_set,
                    "episodes": result.episodes,
                    "success_rate": result.success_rate,
                    "any_success_rate": result.any_success_rate,
                    "mean_return": result.mean_return,
                    "std_return": result.std_return,
                    "env_step": result.env_step,
                    "evaluator": result.sender,
                },
            )
            write_best_policy(path, tensors(), cfg, prov)
    except OSError as e:
        log.error("best policy not written to %s: %s", path, e)
        return False
    log.info(
        "best policy so far: version %d at %d env steps (success %.2f, return %.2f) -> %s",
        result.policy_version,
        result.env_step,
        result.success_rate,
        result.mean_return,
        path,
    )
    return True
