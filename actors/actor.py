"""The actor: one env, a local copy of the policy, transitions out in chunks.

The design in full: docs/design/actors.actor.md.
"""

from __future__ import annotations

import collections
import contextlib
from typing import Any

import numpy as np
import torch

from mvd.agents import Policy
from mvd.config import RunConfig
from mvd.envs import make_from_config, obs_spec
from protocol.messages import Progress, TransitionChunk, Weights, split_position, stream_position
from protocol.receive import ReceiveCounters


def actor_seed(cfg: RunConfig, index: int) -> int:
    return cfg.seed + 1000 * (index + 1)


def load_weights(policy: Policy, w: Weights, refused: ReceiveCounters) -> bool:
    """Load `w` into `policy`; False, counted as "bad_tensors" in `refused` (the reason
    `serve --follow` uses), when its tensor names, shapes or dtypes do not fit: the policy keeps
    its previous weights (`Policy.load_tensors` checks everything before copying)."""
    try:
        policy.load_tensors(w.tensors)
    except (ValueError, RuntimeError) as e:
        refused.drop("bad_tensors", f"weights v{w.policy_version} from {w.sender}: {e}")
        return False
    return True


def actor_id(index: int) -> str:
    return f"actor{index}"


class Actor:
    def __init__(self, cfg: RunConfig, index: int, *, incarnation: int = 0) -> None:
        self.cfg = cfg
        self.index = index
        self.name = actor_id(index)
        self.seed = actor_seed(cfg, index)
        self.env = make_from_config(cfg.env, seed=self.seed, task_seed=cfg.seed)
        self.spec = obs_spec(self.env)
        self.cameras = self.spec.cameras
        self.policy = Policy(cfg.agent, self.spec, seed=self.seed)
        self.policy_version = 0
        """0 until the first weights arrive (the learner's first broadcast is version 1)."""
        self.refused = ReceiveCounters()
        """Weights dropped by `on_weights` ("bad_tensors")."""
        self.progress: Progress | None = None
        self.steps_since_progress = 0
        """Our env steps the newest progress does not count: the unsent chunk's and the sent
        chunks the learner had not ingested yet (`_unacked`)."""
        self._unacked: collections.deque[tuple[int, int]] = collections.deque(maxlen=100_000)
        """(stream position, steps) of each chunk sent and not yet in the learner's progress."""
        self.env_steps = 0
        self.episodes = 0
        self.seq = 0
        self.episode_returns: list[float] = []
        self.env_failures = 0
        """Consecutive env steps that failed or hung (see actors.worker)."""
        self._episode_return = 0.0
        # A restarted actor (incarnation k > 0) must neither replay its predecessor's episodes
        # nor reuse its episode ids: both derive from (seed, incarnation).
        self._become(incarnation)

    # -- inputs ------------------------------------------------------------------------------
    def on_weights(self, w: Weights) -> None:
        # Weights arrive in order from the one learner, so the last one received is the one to
        # use, even with a lower version: a restarted learner resumes from its checkpoint.
        # Weights that do not fit the policy are counted in `refused` and dropped.
        if w.policy_version != self.policy_version and load_weights(self.policy, w, self.refused):
            self.policy_version = w.policy_version

    def on_progress(self, p: Progress) -> None:
        self.progress = p  # in order from the learner; a restarted one may report fewer steps
        known = p.received.get(self.name)
        # p.env_steps counts what the learner ingested: our chunks after `known` (in flight, or
        # in the outbox) and the unsent one are not in it yet (forgetting them let a run
        # overshoot its budget by a chunk or more whenever progress lagged)
        while self._unacked and known is not None and self._unacked[0][0] <= known:
            self._unacked.popleft()
        self.steps_since_progress = sum(n for _, n in self._unacked) + len(self._actions)
        if self.env_steps == 0 and known is not None:
            # Before our first step: the learner has chunks of an actor of our name (one
            # started by hand again, not by the supervisor, which counts restarts): continue
            # after its incarnation, else our chunks would read as its duplicates.
            before, _ = split_position(known)
            if before >= self.incarnation:
                self._become(before + 1)

    def continue_after(self, incarnation: int) -> None:
        """Take an incarnation after `incarnation` (a predecessor's, whose chunks go first)."""
        if self.incarnation <= incarnation:
            self._become(incarnation + 1)

    def _become(self, incarnation: int) -> None:
        """Take `incarnation`: its own episode seeds (goals), random actions and exploration
        noise, so that no incarnation replays another's episodes (a resumed run's actors start
        at incarnation 0 in each `up` and take the one after the learner's: `on_progress`)."""
        self.incarnation = incarnation
        self.rng = np.random.default_rng((self.seed, incarnation))
        self.env.action_space.seed(int(self.rng.integers(2**31 - 1)))
        if incarnation:  # incarnation 0 keeps the policy's own seeding (and its draws)
            self.policy.generator.manual_seed(int(self.rng.integers(2**62)))
        self._start_episode()

    # -- decisions ---------------------------------------------------------------------------
    def run_env_steps(self) -> int:
        """Our best estimate of the run's env steps so far."""
        known = self.progress.env_steps if self.progress else 0
        return known + self.steps_since_progress

    def random_phase(self) -> bool:
        return self.run_env_steps() < self.cfg.learner.init_steps or self.policy_version == 0

    def paused(self) -> bool:
        """Rate limiter: the run is too far ahead of the learner (or the budget is spent)."""
        p = self.progress
        if p is None:
            return False
        if p.done:
            return True
        return self.run_env_steps() >= p.allowed_env_steps

    def waiting_for_weights(self) -> bool:
        """After init_steps an actor waits for its first weights, never afterwards."""
        return self.policy_version == 0 and self.run_env_steps() >= self.cfg.learner.init_steps

    # -- the loop body -----------------------------------------------------------------------
    def _start_episode(self) -> None:
        seed = int(self.rng.integers(2**31 - 1))
        self.obs, self.info = self.env.reset(seed=seed)
        self.episode_id = (self.incarnation << 32) + self.episodes
        self.episode_step = 0
        self._episode_return = 0.0
        self._new_chunk(include_first_frame=True)

    def _new_chunk(self, *, include_first_frame: bool) -> None:
        self._frames: dict[str, list[np.ndarray]] = {c: [] for c in self.cameras}
        self._proprio: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []
        self._success: list[bool] = []
        self._chunk_version = self.policy_version
        self._chunk_first_step = self.episode_step
        if include_first_frame:
            self._record_obs(self.obs)

    def _record_obs(self, obs: dict[str, Any]) -> None:
        for c in self.cameras:
            self._frames[c].append(obs[c][-3:])  # the newest frame of the stack
        if "proprio" in obs:
            self._proprio.append(np.asarray(obs["proprio"], dtype=np.float32))

    def act(self) -> np.ndarray:
        if self.random_phase():
            return self.env.action_space.sample().astype(np.float32)
        with torch.no_grad():
            return self.policy.act(self.obs, self.obs.get("proprio"), deterministic=False)

    def step(self) -> TransitionChunk | None:
        action = self.act()
        if not self._actions:
            self._chunk_version = self.policy_version
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        self._actions.append(np.asarray(action, dtype=np.float32))
        self._rewards.append(float(reward))
        self._terminated.append(bool(terminated))
        self._truncated.append(bool(truncated))
        self._success.append(bool(info.get("is_success", False)))
        self._record_obs(next_obs)
        self._episode_return += float(reward)
        self.obs, self.info = next_obs, info
        self.episode_step += 1
        self.env_steps += 1
        self.steps_since_progress += 1
        episode_over = terminated or truncated
        if not episode_over and len(self._actions) < self.cfg.actor.chunk_steps:
            return None
        chunk = self._chunk()
        if episode_over:
            self.episodes += 1
            self.episode_returns.append(self._episode_return)
            self._start_episode()
        else:
            self._new_chunk(include_first_frame=False)
        return chunk

    def _chunk(self) -> TransitionChunk:
        self.seq += 1
        self._unacked.append((stream_position(self.incarnation, self.seq), len(self._actions)))
        return TransitionChunk(
            run_id=self.cfg.run_id,
            sender=self.name,
            seq=self.seq,
            policy_version=self._chunk_version,
            episode_id=self.episode_id,
            first_step=self._chunk_first_step,
            frames={c: np.stack(v) for c, v in self._frames.items()},
            actions=np.stack(self._actions),
            rewards=np.asarray(self._rewards, dtype=np.float32),
            terminated=np.asarray(self._terminated, dtype=bool),
            truncated=np.asarray(self._truncated, dtype=bool),
            success=np.asarray(self._success, dtype=bool),
            proprio=np.stack(self._proprio) if self._proprio else None,
            incarnation=self.incarnation,
        )

    def restart_env(self) -> None:
        """Replace a broken or hung env; the episode in progress (and its chunk) is lost."""
        with contextlib.suppress(Exception):  # a crashed simulator may fail to close
            self.env.close()
        self.env = make_from_config(
            self.cfg.env, seed=int(self.rng.integers(2**31 - 1)), task_seed=self.cfg.seed
        )
        self._start_episode()

    def close(self) -> None:
        self.env.close()
