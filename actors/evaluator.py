"""The evaluator: owns one camera set and tests the newest policy on it while training runs.

The design in full: docs/design/actors.evaluator.md.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from actors.actor import load_weights
from actors.best_policy import offer_best
from actors.video import EpisodeVideo, TensorBoardVideos, VideoInfo
from mvd.agents import Policy
from mvd.config import RunConfig, camera_set_name, decisions_per_episode, train_cameras
from mvd.envs import make, obs_spec
from mvd.envs.specs import task_spec
from mvd.failures import CameraFeed, check_schedule_cameras, parse_schedule
from protocol.messages import EvalResult, Progress, Weights
from protocol.receive import ReceiveCounters

EVAL_SEED_OFFSET = 10**6


def eval_seed(cfg: RunConfig, env_step: int) -> int:
    """The first episode seed of an evaluation at `env_step` (module doc: paired goals)."""
    return cfg.seed + EVAL_SEED_OFFSET + 1000 * (env_step // cfg.evaluator.eval_every)


log = logging.getLogger("mvd.evaluator")
_T = TypeVar("_T")


@dataclass(frozen=True)
class Episodes:
    """What `Evaluator.play` measured: one entry per episode."""

    returns: list[float]
    final_success: list[bool]
    """Success at the final step (the paper's metric)."""
    any_success: list[bool]
    video: EpisodeVideo | None = None
    """The first episode's frames (`play(record=True)`), not yet written."""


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


def onlooker_subset(
    onlookers: tuple[str, ...], task_cameras: tuple[str, ...], cameras: tuple[str, ...]
) -> tuple[str, ...]:
    """`onlookers` in the order of `task_cameras`; ValueError unless each is a camera of the
    task other than the evaluated `cameras`, named once."""
    allowed = [c for c in task_cameras if c not in cameras]
    if any(c not in allowed for c in onlookers) or len(set(onlookers)) != len(onlookers):
        raise ValueError(
            f"onlooker cameras {tuple(onlookers)} must be cameras of the task {task_cameras} "
            f"other than the evaluated ones {cameras}, each camera once"
        )
    return tuple(c for c in task_cameras if c in onlookers)


class Evaluator:
    def __init__(
        self,
        cfg: RunConfig,
        cameras: tuple[str, ...],
        *,
        name: str | None = None,
        fail_schedule: str | None = None,
        artefacts: bool = True,
        past: Iterable[Mapping[str, str]] = (),
        onlookers: tuple[str, ...] = (),
    ) -> None:
        """`fail_schedule` None: the config's `evaluator.fail_schedule`. `artefacts`: write
        videos and the best policy into the run folder (see the module docstring). `past`: the
        run's eval.csv rows; this evaluator's own (its name, camera set and fail schedule) are
        the evaluations done before a resume (`on_progress`). `onlookers`: other cameras of the
        task, rendered into its videos only (never given to the policy)."""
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
        self.onlookers = onlooker_subset(onlookers, task_spec(e.task).cameras, self.cameras)
        # Render only the cameras evaluated (and onlookers); the policy is built for all
        # training cameras.
        self.env = make(
            e.task,
            cameras=self.cameras + self.onlookers,
            image_size=e.image_size,
            frame_stack=e.frame_stack,
            action_repeat=e.action_repeat,
            seed=cfg.seed + EVAL_SEED_OFFSET,
            proprio=e.proprio,
            render=e.render,
            task_seed=cfg.seed,
        )
        spec = obs_spec(self.env)
        self.spec = type(spec)(all_cams, spec.image_shape, spec.action_dim, spec.proprio_dim)
        self.policy = Policy(cfg.agent, self.spec, seed=cfg.seed + EVAL_SEED_OFFSET)
        self.policy_version = 0
        self.refused = ReceiveCounters()
        """Weights dropped by `on_weights` ("bad_tensors")."""
        self.progress: Progress | None = None
        self.next_eval_step = 0
        self.last_eval_step: int | None = None
        """Env step of the newest evaluation (None before the first)."""
        self.evaluations = 0
        self.past_steps = self._own_steps(past)
        """Env steps of this evaluator's evaluations before this process (from `past`)."""
        self.seq = 0
        self.artefacts = artefacts
        self.run_folder = Path(cfg.runs_dir) / cfg.run_id
        self._warned: set[str] = set()
        self.last_video: VideoInfo | None = None
        """The newest video this evaluator wrote."""
        self.tensorboard = TensorBoardVideos(self.run_folder / "tb", self.name)

    def on_weights(self, w: Weights) -> None:
        # the latest received (see Actor); weights that do not fit are counted and dropped
        if w.policy_version != self.policy_version and load_weights(self.policy, w, self.refused):
            self.policy_version = w.policy_version

    def on_progress(self, p: Progress) -> None:
        if self.progress is None and p.env_steps > 0:
            # A resumed run: its evaluations up to here are on record. (At step 0 the run is
            # new, or started over in its folder: the old rows are another run's.)
            done = [s for s in self.past_steps if s <= p.env_steps]
            if done:
                self.evaluations = len(done)
                self.last_eval_step = done[-1]
                self.next_eval_step = self._next_slot(done[-1])
        self.progress = p

    def _own_steps(self, rows: Iterable[Mapping[str, str]]) -> list[int]:
        """The env steps of the rows this evaluator wrote (`eval_row`'s "evaluator" column is
        "<name>@<pid>"); a row that does not read (another build's columns) is not its own."""
        me = (self.name, self.camera_set, self.fail_schedule)
        steps = []
        for r in rows:
            sender = (r.get("evaluator") or "").rpartition("@")[0]
            if (sender, r.get("camera_set"), r.get("fail_schedule") or "") == me:
                step = r.get("env_step") or ""
                if step.isdigit():
                    steps.append(int(step))
        return sorted(steps)

    def _next_slot(self, env_step: int) -> int:
        every = self.cfg.evaluator.eval_every
        return (env_step // every + 1) * every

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
        progress = self.progress
        env_step = progress.env_steps
        n = episodes or self.cfg.evaluator.eval_episodes
        t0 = time.monotonic()
        base_seed = eval_seed(self.cfg, env_step)
        k = self.cfg.evaluator.video_every
        # the final evaluation: done, or due at the budget before `done` was announced
        final = progress.done or env_step >= self.cfg.total_steps
        record = self.artefacts and k > 0 and (self.evaluations % k == 0 or final)
        played = self.play(n, base_seed, on_step=on_step, record=record, env_step=env_step)
        result = self.result(played, env_step, time.monotonic() - t0)  # wall_s: episodes only
        self.evaluations += 1
        self.next_eval_step = self._next_slot(env_step)
        self.last_eval_step = env_step
        if played.video is not None:
            path = self.run_folder / "videos" / f"{self.name}-step{env_step:09d}.mp4"
            self.last_video = self._guarded("video", functools.partial(played.video.write, path))
            tag = f"video/{self.name.removeprefix('eval-')}"
            add = functools.partial(self.tensorboard.add, tag, played.video, env_step)
            self._guarded("TensorBoard video", add)
        if self.artefacts:
            self._guarded(
                "best policy",
                lambda: offer_best(self.cfg, result, self.policy.tensors, updates=progress.updates),
            )
        return result

    def result(self, played: Episodes, env_step: int, wall_s: float) -> EvalResult:
        """The `EvalResult` of `play`'s episodes (bumps the message sequence number)."""
        self.seq += 1
        return EvalResult(
            run_id=self.cfg.run_id,
            sender=self.name,
            seq=self.seq,
            policy_version=self.policy_version,
            env_step=env_step,
            camera_set=self.camera_set,
            cameras=self.cameras,
            episodes=len(played.returns),
            mean_return=float(np.mean(played.returns)),
            std_return=float(np.std(played.returns)),
            success_rate=float(np.mean(played.final_success)),
            any_success_rate=float(np.mean(played.any_success)),
            fail_schedule=self.fail_schedule,
            wall_s=wall_s,
        )

    def play(
        self,
        episodes: int,
        base_seed: int,
        *,
        on_step: Callable[[], None] | None = None,
        on_episode: Callable[[float, bool, bool], None] | None = None,
        record: bool = False,
        env_step: int | None = None,
        deterministic: bool = True,
    ) -> Episodes:
        """`episodes` episodes on env seeds base_seed, base_seed + 1, ... with the policy held
        now, its deterministic action (the paper's evaluation; `deterministic=False`: sampled
        from the policy's own seeded generator); `record`: keep the first episode's video
        frames (`env_step` goes into its title); `on_episode(return, final-step success,
        any-step success)` after each. Writes nothing."""
        returns, final, anyst = [], [], []
        steps = decisions_per_episode(self.cfg)
        first: EpisodeVideo | None = None
        drawn = self.cameras + self.onlookers  # what a recorded episode's video shows
        for k in range(episodes):
            obs, info = self.env.reset(seed=base_seed + k)
            feed = CameraFeed(self.failures.timeline(self.cameras, steps, episode=base_seed + k))
            rec = self._new_video(env_step) if record and k == 0 else None
            ret, done, any_success, success, t = 0.0, False, False, False, 0
            while not done:
                seen = feed.observe(t, obs)  # only the cameras delivering at decision t
                with torch.no_grad():
                    action = self.policy.act(
                        seen,
                        seen.get("proprio"),
                        cameras=feed.cameras(t),
                        deterministic=deterministic,
                    )
                # the newest frames, copied: the env may reuse its arrays on the next step
                shown = {c: np.array(obs[c][-3:]) for c in drawn} if rec is not None else {}
                obs, reward, terminated, truncated, info = self.env.step(action)
                ret += float(reward)
                if on_step is not None:
                    on_step()
                success = bool(info.get("is_success", False))
                any_success = any_success or success
                done = terminated or truncated
                if rec is not None:
                    rec.add(
                        shown,
                        feed.cameras(t) + self.onlookers,
                        step=t,
                        steps=steps,
                        reward=float(reward),
                        success=success,
                    )
                t += 1
            if rec is not None:
                rec.finish(obs, feed.cameras(t) + self.onlookers, success=success)
                first = rec
            returns.append(ret)
            final.append(success)
            anyst.append(any_success)
            if on_episode is not None:
                on_episode(ret, success, any_success)
        return Episodes(returns, final, anyst, first)

    def _new_video(self, env_step: int | None) -> EpisodeVideo:
        parts = [self.cfg.run_id, f"cameras {self.camera_set}", f"policy v{self.policy_version}"]
        if env_step is not None:
            parts.append(f"env step {env_step:,}")
        if self.fail_schedule:
            parts.append(f"failing {self.fail_schedule}")
        return EpisodeVideo(
            self.cameras + self.onlookers,
            self.spec.image_shape[-1],
            title="   ".join(parts),
            onlookers=self.onlookers,
        )

    def _guarded(self, what: str, fn: Callable[[], _T]) -> _T | None:
        """`fn()`, or None with one logged error per kind: artefacts never fail an evaluation."""
        try:
            return fn()
        except Exception as e:  # ffmpeg missing, disk full, ...: the evaluation matters more
            if what not in self._warned:
                self._warned.add(what)
                log.error(
                    "%s: %s not written (%s: %s); evaluations go on",
                    self.name,
                    what,
                    type(e).__name__,
                    e,
                )
            return None

    def close(self) -> None:
        self.env.close()
        self.tensorboard.close()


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
