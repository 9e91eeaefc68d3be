"""The evaluator: owns one camera set and tests the newest policy on it while training runs.

Every `eval_every` env steps of learner progress (and once more when the run is done) it plays
`eval_episodes` deterministic episodes on fresh seeds, with z built only from its cameras
(DESIGN.md section 3: one camera -> (s_c, p_c); a subset -> i, j drawn from the subset), and
reports return, final-step success (the paper's metric) and any-step success.

With a fail schedule (`evaluator.fail_schedule`, grammar in `mvd.failures`) cameras stop
and resume delivering frames *during* each episode: at every decision the policy acts on the
cameras still delivering, and the episode plays on to its end (no restart).
`camera_subset` puts a user's camera list in the run's camera order (the CLI uses it), so that
`evaluate --cameras b,a` is the set `up --evaluators subsets` calls "a+b" (or "all").

    ev = Evaluator(cfg, cameras=("third_person_front",), fail_schedule="third_person_front@25")
    ev.on_weights(w); ev.on_progress(p)
    if ev.due(): result = ev.evaluate(); publish(result); eval_csv.append(eval_row(result))
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
import torch

from mvd.agents import Policy
from mvd.config import RunConfig, camera_set_name, decisions_per_episode, train_cameras
from mvd.envs import make, obs_spec
from mvd.failures import CameraFeed, check_schedule_cameras, parse_schedule
from protocol.messages import EvalResult, Progress, Weights

EVAL_SEED_OFFSET = 10**6


def camera_subset(cameras: tuple[str, ...], all_cameras: tuple[str, ...]) -> tuple[str, ...]:
    """`cameras` in the order of `all_cameras` (the run's); ValueError unless they are a
    non-empty subset of it, each named once."""
    unknown = set(cameras) - set(all_cameras)
    if not cameras or unknown or len(set(cameras)) != len(cameras):
        raise ValueError(
            f"evaluator cameras {tuple(cameras)} must be a non-empty subset of {all_cameras}, "
            "each camera once"
        )
    return tuple(c for c in all_cameras if c in cameras)


class Evaluator:
    def __init__(
        self,
        cfg: RunConfig,
        cameras: tuple[str, ...],
        *,
        name: str | None = None,
        fail_schedule: str | None = None,
    ) -> None:
        """`fail_schedule` None: the config's `evaluator.fail_schedule`."""
        self.cfg = cfg
        all_cams = train_cameras(cfg)
        camera_subset(cameras, all_cams)  # validated; kept in the given order (process names)
        self.cameras = tuple(cameras)
        self.failures = parse_schedule(
            cfg.evaluator.fail_schedule if fail_schedule is None else fail_schedule
        )
        check_schedule_cameras(self.failures, all_cams)
        self.fail_schedule = self.failures.text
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
        self.last_eval_step: int | None = None
        """Env step of the newest evaluation (None before the first)."""
        self.evaluations = 0
        self.seq = 0

    def on_weights(self, w: Weights) -> None:
        if w.policy_version != self.policy_version:  # the latest received (see Actor)
            self.policy.load_tensors(w.tensors)
            self.policy_version = w.policy_version

    def on_progress(self, p: Progress) -> None:
        self.progress = p

    def due(self) -> bool:
        """An evaluation is due: progress crossed the next multiple of eval_every, or the run is
        done and its final step has not been evaluated yet."""
        p = self.progress
        if p is None or self.policy_version == 0:
            return False
        if p.done:
            return self.last_eval_step is None or self.last_eval_step < p.env_steps
        return p.env_steps >= self.next_eval_step

    def evaluate(
        self, episodes: int | None = None, on_step: Callable[[], None] | None = None
    ) -> EvalResult:
        """Play the episodes; `on_step` is called after every env step (heartbeats)."""
        assert self.progress is not None
        env_step = self.progress.env_steps
        n = episodes or self.cfg.evaluator.eval_episodes
        t0 = time.monotonic()
        returns, final, anyst = [], [], []
        base_seed = self.cfg.seed + EVAL_SEED_OFFSET + 1000 * self.evaluations
        steps = decisions_per_episode(self.cfg)
        for k in range(n):
            obs, info = self.env.reset(seed=base_seed + k)
            feed = CameraFeed(self.failures.timeline(self.cameras, steps, episode=base_seed + k))
            ret, done, any_success, success, t = 0.0, False, False, False, 0
            while not done:
                seen = feed.observe(t, obs)  # only the cameras delivering at decision t
                with torch.no_grad():
                    action = self.policy.act(
                        seen, seen.get("proprio"), cameras=feed.cameras(t), deterministic=True
                    )
                obs, reward, terminated, truncated, info = self.env.step(action)
                t += 1
                ret += float(reward)
                if on_step is not None:
                    on_step()
                success = bool(info.get("is_success", False))
                any_success = any_success or success
                done = terminated or truncated
            returns.append(ret)
            final.append(success)
            anyst.append(any_success)
        self.evaluations += 1
        every = self.cfg.evaluator.eval_every
        self.next_eval_step = (env_step // every + 1) * every
        self.last_eval_step = env_step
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
            fail_schedule=self.fail_schedule,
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
