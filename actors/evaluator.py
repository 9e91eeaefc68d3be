"""The evaluator: owns one camera set and tests the newest policy on it while training runs.

Every `eval_every` env steps of learner progress (and once more when the run is done) it plays
`eval_episodes` deterministic episodes on fresh seeds, with z built only from its cameras
(DESIGN.md section 3: one camera -> (s_c, p_c); a subset -> i, j drawn from the subset), and
reports return, final-step success (the paper's metric) and any-step success.

    ev = Evaluator(cfg, cameras=("third_person_front",))
    ev.on_weights(w); ev.on_progress(p)
    if ev.due(): result = ev.evaluate(); publish(result); eval_csv.append(eval_row(result))
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from mvd.agents import Policy
from mvd.config import RunConfig, camera_set_name, train_cameras
from mvd.envs import make, obs_spec
from protocol.messages import EvalResult, Progress, Weights

EVAL_SEED_OFFSET = 10**6


class Evaluator:
    def __init__(
        self, cfg: RunConfig, cameras: tuple[str, ...], *, name: str | None = None
    ) -> None:
        self.cfg = cfg
        self.cameras = tuple(cameras)
        all_cams = train_cameras(cfg)
        unknown = set(self.cameras) - set(all_cams)
        if not self.cameras or unknown:
            raise ValueError(
                f"evaluator cameras {self.cameras} must be a non-empty subset of {all_cams}"
            )
        self.camera_set = camera_set_name(self.cameras, all_cams)
        self.name = name or f"eval-{self.camera_set}"
        e = cfg.env
        # Render only the cameras evaluated; the policy is built for all training cameras.
        self.env = make(
            e.task,
            cameras=self.cameras,
            image_size=e.image_size,
            frame_stack=e.frame_stack,
            action_repeat=e.action_repeat,
            seed=cfg.seed + EVAL_SEED_OFFSET,
            proprio=e.proprio,
            render=e.render,
        )
        spec = obs_spec(self.env)
        self.spec = type(spec)(all_cams, spec.image_shape, spec.action_dim, spec.proprio_dim)
        self.policy = Policy(cfg.agent, self.spec, seed=cfg.seed + EVAL_SEED_OFFSET)
        self.policy_version = 0
        self.progress: Progress | None = None
        self.next_eval_step = 0
        self.evaluations = 0
        self.seq = 0

    def on_weights(self, w: Weights) -> None:
        if w.policy_version > self.policy_version:
            self.policy.load_tensors(w.tensors)
            self.policy_version = w.policy_version

    def on_progress(self, p: Progress) -> None:
        if self.progress is None or p.env_steps >= self.progress.env_steps:
            self.progress = p

    def due(self) -> bool:
        """An evaluation is due: progress crossed the next multiple of eval_every, or the run is
        done and its final step has not been evaluated yet."""
        p = self.progress
        if p is None or self.policy_version == 0:
            return False
        if p.done:
            return self.next_eval_step <= p.env_steps or self.evaluations == 0
        return p.env_steps >= self.next_eval_step

    def evaluate(self, episodes: int | None = None) -> EvalResult:
        assert self.progress is not None
        env_step = self.progress.env_steps
        n = episodes or self.cfg.evaluator.eval_episodes
        t0 = time.monotonic()
        returns, final, anyst = [], [], []
        base_seed = self.cfg.seed + EVAL_SEED_OFFSET + 1000 * self.evaluations
        for k in range(n):
            obs, info = self.env.reset(seed=base_seed + k)
            ret, done, any_success, success = 0.0, False, False, False
            while not done:
                with torch.no_grad():
                    action = self.policy.act(
                        obs, obs.get("proprio"), cameras=self.cameras, deterministic=True
                    )
                obs, reward, terminated, truncated, info = self.env.step(action)
                ret += float(reward)
                success = bool(info.get("is_success", False))
                any_success = any_success or success
                done = terminated or truncated
            returns.append(ret)
            final.append(success)
            anyst.append(any_success)
        self.evaluations += 1
        every = self.cfg.evaluator.eval_every
        self.next_eval_step = (env_step // every + 1) * every
        self.seq += 1
        return EvalResult(
            run_id=self.cfg.run_id,
            sender=self.name,
            seq=self.seq,
            policy_version=self.policy_version,
            env_step=env_step,
            camera_set=self.camera_set,
            cameras=self.cameras,
            episodes=n,
            mean_return=float(np.mean(returns)),
            std_return=float(np.std(returns)),
            success_rate=float(np.mean(final)),
            any_success_rate=float(np.mean(anyst)),
            fail_schedule="",
            wall_s=time.monotonic() - t0,
        )

    def close(self) -> None:
        self.env.close()


def eval_row(r: EvalResult) -> dict[str, object]:
    """An EvalResult as a row of eval.csv (mvd.runlog.EVAL_COLUMNS)."""
    return {
        "time": time.time(),
        "env_step": r.env_step,
        "policy_version": r.policy_version,
        "camera_set": r.camera_set,
        "episodes": r.episodes,
        "mean_return": r.mean_return,
        "std_return": r.std_return,
        "success_rate": r.success_rate,
        "any_success_rate": r.any_success_rate,
        "fail_schedule": r.fail_schedule,
        "wall_s": r.wall_s,
        "evaluator": f"{r.sender}@{os.getpid()}",
    }
