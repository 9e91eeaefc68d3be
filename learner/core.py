"""The learner as a pure state machine: ingest chunks, update at the configured ratio, report.

The design in full: docs/design/learner.core.md.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learner.rate_limiter import RateLimiter
from mvd.agents import UpdateStats, make_agent
from mvd.checkpoint import (
    CheckpointWriteError,
    NoReadableCheckpointError,
    corrupt_checkpoints,
    list_checkpoints,
    load_latest,
    read_replay,
    save_checkpoint,
)
from mvd.config import RunConfig, min_decisions_per_episode
from mvd.replay import ReplayBuffer
from mvd.runlog import WindowRate
from mvd.types import Batch, ObsSpec
from protocol.messages import Progress, TransitionChunk, Weights, split_position
from protocol.receive import ReceiveCounters
from protocol.trust import LEARNER_SENDER

LEARNER_ID = LEARNER_SENDER
log = logging.getLogger("mvd.learner")
MAX_SEQ_JUMP = 10**6
"""A sequence number further than this past the sender's last one is dropped (`ingest`)."""
NOT_MESSAGES = frozenset(
    ["seq_gaps", "replay_unlinked", "actor_restarts", "checkpoint_write_errors", "duplicate_chunks"]
)
"""Progress `drops` entries that count something else than dropped messages."""


@dataclass
class Counters:
    env_steps: int = 0
    """Env steps ingested (all actors), including the init_steps of random actions."""
    updates: int = 0
    policy_version: int = 0
    chunks: int = 0
    seq_gaps: int = 0
    """Chunks missing according to per-actor sequence numbers."""
    replay_dropped: int = 0
    """Transitions the replay could not link to an episode (after a gap)."""
    sender_restarts: int = 0
    """Times an actor's sequence numbers began again (the actor process restarted)."""
    duplicate_chunks: int = 0
    """Chunks already ingested, or from an actor's earlier incarnation: an actor resends what
    came after a learner's checkpoint when it is back, and this learner may have had some."""
    past_budget_steps: int = 0
    """Env steps that arrived past `total_steps` and were not ingested: with several actors
    each may take a chunk toward the budget's last steps (none sees another's unsent steps)."""
    refill_until: int = 0
    """Resumed without a replay: no update before the run's env steps reach this (the resume's
    env steps + `learner.init_steps`: the replay refills with the policy's own steps first, as a
    new run's starts with random ones, rather than training on the first batch that arrives)."""


class Learner:
    def __init__(self, cfg: RunConfig, spec: ObsSpec) -> None:
        self.cfg = cfg
        self.spec = spec
        self.agent = make_agent(cfg.agent, spec, seed=cfg.seed)
        prefetch = cfg.learner.prefetch
        self.prefetch = prefetch == "on" or (
            prefetch == "auto" and self.agent.device.type == "cuda"
        )
        """Draw the next batch right after launching an update (`maybe_update`)."""
        self._prefetched: tuple[Mapping[str, Any], Batch] | None = None
        """(the sample generator's state before the draw, the drawn batch) when prefetching."""
        self._copy_stream = (
            torch.cuda.Stream(self.agent.device)
            if self.prefetch and self.agent.device.type == "cuda"
            else None
        )
        self.replay = ReplayBuffer(
            spec,
            cfg.learner.replay_capacity,
            seed=cfg.seed,
            device="cpu" if self.prefetch else cfg.agent.device,  # prefetch: Batch.to moves it
            min_episode_len=min_decisions_per_episode(cfg),
            max_streams=max(16, 2 * cfg.actor.num_actors),
        )
        self.sample_rng = np.random.default_rng(cfg.seed)
        self.limiter = RateLimiter(
            ratio=cfg.learner.updates_per_step,
            init_steps=cfg.learner.init_steps,
            max_ahead=cfg.learner.max_ahead,
        )
        self.counters = Counters()
        self.refused = ReceiveCounters()
        """Chunks dropped by `ingest`, by reason (not checkpointed)."""
        self.last_seq: dict[str, int] = {}
        """Actor -> `stream_position` (incarnation << 32 | seq) of its newest ingested chunk."""
        self.checkpointed: dict[str, int] = {}
        """`last_seq` as the newest checkpoint written (or resumed from) holds it."""
        self.lags: deque[int] = deque(maxlen=1000)
        self.lags_updates: deque[int] = deque(maxlen=1000)
        """Updates from the broadcast of a chunk's acting weights to the chunk's ingest."""
        self._version_updates: dict[int, int] = {}
        """Update count at each policy version's broadcast."""
        self.checkpoint_write_errors = 0
        """Checkpoints that could not be written (`save_checkpoint`; in the progress drops)."""
        self.last_checkpoint_error = ""
        self._verified: set[tuple[str, int, int]] = set()
        """Checkpoint files this learner found readable (each is checked once)."""
        self.resume_report: list[str] = []
        """What `resume` passed over or fell back to, one line each (for the console)."""
        self.last_stats: dict[str, float] = {}
        self._previous_stats: UpdateStats | None = None
        self.acting_version = 0
        """The newest policy version that chose actions in an ingested chunk."""
        self._interval_rates = (WindowRate(0.0, min_span_s=1e-6), WindowRate(0.0, min_span_s=1e-6))
        """Env steps and updates per second since the previous progress message."""
        self._progress_seq = 0
        self._weights_seq = 0

    # -- data --------------------------------------------------------------------------------
    def ingest(self, chunk: TransitionChunk) -> TransitionChunk | None:
        """Insert an actor's chunk into the replay; count sequence gaps and policy lag.

        Never raises because of what a chunk holds; a chunk that does not fit is counted in
        `refused` (shown in the progress message's `drops`) and dropped, the replay unchanged:
        - "implausible_seq": the sequence number jumped more than `MAX_SEQ_JUMP` past the
          sender's last one (no actor sends 10**6 chunks while the learner misses them all);
          the sender's last sequence number stays, so its next real chunk continues normally.
        - "bad_chunk_cameras" / "bad_chunk_frames" / "bad_chunk_actions" / "bad_chunk_proprio":
          the camera set, frame shape/dtype, action size or proprio does not match the run's
          spec; "bad_chunk": anything else the replay refuses (it checks before changing
          anything). Such a chunk still counts as received for the sequence numbers (no gap).
        A chunk at or before the sender's last `stream_position` (resent by an actor that
        could not know this learner had it, or from an earlier incarnation of the actor) is
        counted in `counters.duplicate_chunks` and dropped; one from a later incarnation
        begins the actor's stream again (`sender_restarts`; its open episode is forgotten).
        The run ingests exactly `total_steps`: a chunk that crosses it goes in up to it, one past
        it not at all (`counters.past_budget_steps`); both count as received.
        Returns the chunk as it went into the replay (cut at the budget), or None.
        """
        prev = self.last_seq.get(chunk.sender)
        if prev is not None:
            prev_inc, prev_seq = split_position(prev)
            if chunk.position <= prev:
                # resent while this learner had it (the actor cannot know what was in
                # flight), or from an incarnation before the one this learner hears from now
                self.counters.duplicate_chunks += 1
                return None
            if chunk.incarnation == prev_inc:
                if chunk.seq > prev_seq + MAX_SEQ_JUMP:
                    why = f"{chunk.sender}: seq {chunk.seq} after {prev_seq}"
                    self.refused.drop("implausible_seq", why)
                    return None
                self.counters.seq_gaps += chunk.seq - prev_seq - 1
            else:
                # the actor restarted (its sequence begins again at 1): its open episode is lost
                self.counters.sender_restarts += 1
                self.replay.forget_stream(chunk.sender)
                self.counters.seq_gaps += min(chunk.seq - 1, MAX_SEQ_JUMP)
        self.last_seq[chunk.sender] = chunk.position
        left = self.cfg.total_steps - self.counters.env_steps
        if chunk.steps > left:
            self.counters.past_budget_steps += chunk.steps - max(left, 0)
            if left <= 0:
                return None
            chunk = chunk.head(left)
        before = self.replay.dropped
        try:
            self.replay.add_chunk(
                chunk.sender,
                chunk.episode_id,
                chunk.first_step,
                chunk.frames,
                chunk.actions,
                chunk.rewards,
                chunk.terminated,
                chunk.truncated,
                chunk.proprio if self.spec.proprio_dim else None,
            )
        except ValueError as e:
            self.refused.drop(self._misfit(chunk), f"chunk {chunk.sender}#{chunk.seq}: {e}")
            return None
        self.counters.replay_dropped += self.replay.dropped - before
        steps = len(chunk.rewards)
        steps_before = self.counters.env_steps
        self.counters.env_steps += steps
        self.counters.chunks += 1
        self.acting_version = max(self.acting_version, chunk.policy_version)
        # version 0 = random actions, no policy to be stale; the run's first init_steps are
        # random too, though actors stamp them with the weights they hold
        if chunk.policy_version > 0 and steps_before >= self.cfg.learner.init_steps:
            self.lags.append(self.counters.policy_version - chunk.policy_version)
            at = self._version_updates.get(chunk.policy_version)
            if at is not None:  # None: broadcast before a resume
                self.lags_updates.append(self.counters.updates - at)
        return chunk

    def _misfit(self, chunk: TransitionChunk) -> str:
        """The reason the replay refused `chunk` (for the counters; the replay says the rest)."""
        spec = self.spec
        if set(chunk.frames) != set(spec.cameras):
            return "bad_chunk_cameras"
        if any(
            f.dtype != np.uint8 or f.shape[2:] != spec.image_shape[1:]
            for f in chunk.frames.values()
        ):
            return "bad_chunk_frames"
        if chunk.actions.shape[1:] != (spec.action_dim,):
            return "bad_chunk_actions"
        if spec.proprio_dim and (
            chunk.proprio is None or chunk.proprio.shape[1:] != (spec.proprio_dim,)
        ):
            return "bad_chunk_proprio"
        return "bad_chunk"

    # -- updates -----------------------------------------------------------------------------
    def may_update(self) -> bool:
        c = self.counters
        return (
            len(self.replay) >= self.cfg.agent.batch_size
            and c.env_steps >= c.refill_until
            and self.limiter.may_update(c.env_steps, c.updates)
        )

    def maybe_update(self) -> dict[str, float] | None:
        """One gradient update if the rate limiter allows it; its stats as floats (logged
        every `log_every` updates only: converting them syncs the device)."""
        if not self.may_update():
            return None
        batch = self._take_batch()
        stats = self.agent.update(batch)  # on a GPU: queued, the device works on while ...
        self.counters.updates += 1
        if self.prefetch:  # ... the next batch is drawn and copied
            state = self.sample_rng.bit_generator.state
            self._prefetched = (state, self._draw())
        previous, self._previous_stats = self._previous_stats, stats
        if self.counters.updates % self.cfg.learner.log_every == 0:
            # The actor and α step every other update: the logged row takes their values from
            # the previous update when this one had none (else actor_loss/entropy were NaN
            # in every row whenever log_every is even).
            floats = stats.to_floats()
            if previous is not None:
                floats = {**previous.to_floats(), **floats}
            self.last_stats = floats
            return self.last_stats
        return {}

    @property
    def batch_waiting(self) -> bool:
        """A prefetched batch waits for the next update."""
        return self._prefetched is not None

    def _draw(self) -> Batch:
        """A batch from the replay with the learner's generator; when prefetching, moved to the
        device on the copy stream (pinned memory, non_blocking)."""
        batch = self.replay.sample(self.cfg.agent.batch_size, self.sample_rng)
        if not self.prefetch:
            return batch  # the replay put it on agent.device already
        if self._copy_stream is None:
            return batch.to(self.agent.device)
        with torch.cuda.stream(self._copy_stream):
            return batch.to(self.agent.device, non_blocking=True)

    def _take_batch(self) -> Batch:
        """The prefetched batch (its copy ordered before this update's kernels), else a new one.
        A prefetched batch was drawn one update early, from the replay as it was then."""
        if self._prefetched is None:
            batch = self._draw()
        else:
            batch, self._prefetched = self._prefetched[1], None
        if self._copy_stream is not None:
            current = torch.cuda.current_stream(self.agent.device)
            current.wait_stream(self._copy_stream)
            for t in batch.tensors():  # the caching allocator: in use on this stream too
                t.record_stream(current)
        return batch

    def allowed_env_steps(self) -> int:
        """Where actors must pause: the rate limiter's bound, except while the replay holds too
        little for a batch (the learner cannot update: at the start, or resumed from a
        checkpoint without its replay, until `Counters.refill_until`), when the actors must bring
        data or both sides wait."""
        c = self.counters
        allowed = self.limiter.allowed_env_steps(c.updates)
        missing = self.cfg.agent.batch_size - len(self.replay)
        if missing > 0:
            allowed = max(allowed, c.env_steps + missing + self.cfg.learner.max_ahead)
        if c.env_steps < c.refill_until:
            allowed = max(allowed, c.refill_until + self.cfg.learner.max_ahead)
        return allowed

    def weights_due(self) -> bool:
        return (
            self.counters.updates > 0
            and self.counters.updates % self.cfg.learner.weights_every == 0
        )

    def target_updates(self) -> int:
        return self.limiter.target_updates(min(self.counters.env_steps, self.cfg.total_steps))

    @property
    def done(self) -> bool:
        """The env step budget is spent and the updates it allows are done."""
        return (
            self.counters.env_steps >= self.cfg.total_steps
            and self.counters.updates >= self.target_updates()
        ) or (self.counters.env_steps >= self.cfg.total_steps and not self._can_ever_update())

    def _can_ever_update(self) -> bool:
        return len(self.replay) >= self.cfg.agent.batch_size

    # -- messages ----------------------------------------------------------------------------
    def weights_message(self, *, bump: bool = True) -> Weights:
        """The policy's weights (encoders + actor) as a message; bumps policy_version."""
        if bump:
            self.counters.policy_version += 1
            self._version_updates[self.counters.policy_version] = self.counters.updates
        tensors = {
            k: v.detach().to("cpu", torch.float32).contiguous().numpy()
            for k, v in self.agent.policy_tensors().items()
        }
        self._weights_seq += 1
        return Weights(
            run_id=self.cfg.run_id,
            sender=LEARNER_ID,
            seq=self._weights_seq,
            policy_version=self.counters.policy_version,
            tensors=tensors,
        )

    def _write_errors(self) -> dict[str, int]:
        n = self.checkpoint_write_errors
        return {"checkpoint_write_errors": n} if n else {}

    def progress_message(self, drops: dict[str, int], *, done: bool | None = None) -> Progress:
        c = self.counters
        now = time.monotonic()
        ingest, update = self._interval_rates
        ingest_rate = ingest.add(now, c.env_steps) or 0.0
        update_rate = update.add(now, c.updates) or 0.0
        lags = list(self.lags) or [0]
        self._progress_seq += 1
        return Progress(
            run_id=self.cfg.run_id,
            sender=LEARNER_ID,
            seq=self._progress_seq,
            policy_version=c.policy_version,
            env_steps=c.env_steps,
            updates=c.updates,
            replay_size=len(self.replay),
            replay_bytes=int(self.replay.nbytes),
            utd=self.limiter.utd(c.env_steps, c.updates),
            policy_lag_min=max(0, int(min(lags))),
            policy_lag_avg=max(0.0, float(np.mean(lags))),
            policy_lag_max=max(0, int(max(lags))),
            ingest_steps_per_s=ingest_rate,
            updates_per_s=update_rate,
            learner_waiting=not self.may_update() and c.env_steps < self.cfg.total_steps,
            learner_wait_s=self.limiter.learner_wait_s,
            actors_should_pause=c.env_steps >= self.allowed_env_steps(),
            allowed_env_steps=min(self.allowed_env_steps(), self.cfg.total_steps),
            init_steps_done=c.env_steps >= self.cfg.learner.init_steps,
            drops={
                **drops,
                **self.refused.dropped,
                "seq_gaps": c.seq_gaps,
                "replay_unlinked": c.replay_dropped,
                "actor_restarts": c.sender_restarts,
                "duplicate_chunks": c.duplicate_chunks,
                **self._write_errors(),
            },
            done=self.done if done is None else done,
            received=dict(self.last_seq),
            checkpointed=dict(self.checkpointed),
        )

    def progress_row(self, p: Progress) -> dict[str, float | int]:
        s = self.last_stats
        return {
            "time": time.time(),
            "env_steps": p.env_steps,
            "updates": p.updates,
            "policy_version": p.policy_version,
            "acting_policy_version": self.acting_version,
            "replay_size": p.replay_size,
            "replay_bytes": p.replay_bytes,
            "utd": p.utd,
            "policy_lag_min": p.policy_lag_min,
            "policy_lag_avg": p.policy_lag_avg,
            "policy_lag_max": p.policy_lag_max,
            "ingest_steps_per_s": p.ingest_steps_per_s,
            "updates_per_s": p.updates_per_s,
            "learner_wait_s": p.learner_wait_s,
            "dropped": sum(v for k, v in p.drops.items() if k not in NOT_MESSAGES),
            "seq_gaps": self.counters.seq_gaps,
            "replay_unlinked": self.counters.replay_dropped,
            "actor_restarts": self.counters.sender_restarts,
            "critic_loss": s.get("critic_loss", float("nan")),
            "actor_loss": s.get("actor_loss", float("nan")),
            "alpha": s.get("alpha", float("nan")),
            "entropy": s.get("entropy", float("nan")),
            "q": s.get("q1", float("nan")),
            "mvd_shared": s.get("mvd_shared", float("nan")),
            "mvd_private": s.get("mvd_private", float("nan")),
            "recon_loss": s.get("recon_loss", float("nan")),
            "vib_kl": s.get("vib_kl", float("nan")),
            "policy_lag_updates_avg": float(np.mean(self.lags_updates or [0])),
            "policy_lag_updates_max": max(self.lags_updates, default=0),
        }

    # -- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything but the replay (which `save_checkpoint` writes beside it)."""
        c = self.counters
        state: dict[str, Any] = {
            "agent": self.agent.state_dict(),
            "counters": {
                "env_steps": c.env_steps,
                "updates": c.updates,
                "policy_version": c.policy_version,
                "chunks": c.chunks,
                "seq_gaps": c.seq_gaps,
                "replay_dropped": c.replay_dropped,
                "sender_restarts": c.sender_restarts,
                "duplicate_chunks": c.duplicate_chunks,
                "past_budget_steps": c.past_budget_steps,
                "refill_until": c.refill_until,
            },
            "limiter": self.limiter.state_dict(),
            # With a batch prefetched, the generator as it was before that draw: a resume draws
            # the same batch again (the checkpoint does not carry the batch itself).
            "sample_rng": self.sample_rng.bit_generator.state
            if self._prefetched is None
            else self._prefetched[0],
            # per-actor stream positions (incarnation << 32 | seq; older checkpoints hold the
            # seq alone, the same for a first incarnation): the actors resend what came after
            "last_seq": dict(self.last_seq),
            "acting_version": self.acting_version,
            "lags": list(self.lags),
        }
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        for k, v in state["counters"].items():
            setattr(self.counters, k, int(v))
        self.limiter.load_state_dict(state["limiter"])
        self.sample_rng.bit_generator.state = state["sample_rng"]
        self._prefetched = None  # drawn from the replay before this state
        # older checkpoints lack these
        self.last_seq = {str(k): int(v) for k, v in state.get("last_seq", {}).items()}
        self.checkpointed = dict(self.last_seq)
        self.acting_version = int(state.get("acting_version", 0))
        self.lags = deque((int(v) for v in state.get("lags", [])), maxlen=self.lags.maxlen)

    def save_checkpoint(
        self, folder: Path, *, report: Callable[[str], object] = log.warning, **kw: Any
    ) -> Path | None:
        """Write a checkpoint of this learner (and its replay when `learner.save_replay`) into
        `folder`, keeping the newest `learner.keep_checkpoints` readable ones. Nothing may ingest
        meanwhile. A write error (disk full) is reported (`report`, `checkpoint_write_errors`
        in the progress drops, `last_checkpoint_error`) and returns None: training goes on and
        the next call tries again; nothing written before is lost. `kw` goes to
        `checkpoint.save_checkpoint` (tests inject a failing `opener`)."""
        state = {**self.state_dict(), "config": self.cfg.to_dict()}
        replay = self.replay.state_dict(copy=False) if self.cfg.learner.save_replay else None
        try:
            path = save_checkpoint(
                folder,
                self.counters.updates,
                state,
                self.cfg.learner.keep_checkpoints,
                replay=replay,
                log=report,
                verified=self._verified,
                **kw,
            )
            self.checkpointed = dict(state["last_seq"])
            return path
        except CheckpointWriteError as e:
            self.checkpoint_write_errors += 1
            self.last_checkpoint_error = str(e)
            report(
                f"{e} (write error {self.checkpoint_write_errors}; training goes on, "
                "the next checkpoint tries again)"
            )
            return None

    def resume(
        self, folder: Path, log: Callable[[str], object] = print, *, fresh: bool = False
    ) -> Path | None:
        """Restore the newest checkpoint in `folder` whose .pt and replay are intact, moving
        corrupt ones aside (`*.corrupt`) with a message (`log`, also kept in `resume_report`);
        None, and nothing changed, when the folder has no checkpoint. Falls back to the newest
        readable .pt with an empty replay when no replay is intact (reported). Resumed with an
        empty replay, it waits for `learner.init_steps` more env steps before the next update
        (`Counters.refill_until`).

        A folder with checkpoints none of which is readable raises
        `NoReadableCheckpointError` (starting from 0 would silently lose the run) unless
        `fresh` (the CLI's `--fresh`): then it says so and returns None."""
        self.resume_report = []

        def say(msg: str) -> None:
            self.resume_report.append(msg)
            log(msg)

        found = load_latest(folder, say, replay=True, quarantine=True)
        replay_lost = False
        if found is None:
            found = load_latest(folder, say, replay=False)
            replay_lost = found is not None
        if found is None:
            aside = corrupt_checkpoints(folder)
            if aside and not fresh:
                raise NoReadableCheckpointError(
                    f"{folder} holds {len(aside)} checkpoint(s), none readable (moved aside: "
                    f"{', '.join(p.name for p in aside)}): refusing to start the run over; "
                    "start it fresh on purpose with fresh=True (mvd-cluster up --fresh)"
                )
            if aside:
                say(
                    f"no readable checkpoint in {folder} ({len(aside)} kept as *.corrupt): "
                    "starting over from 0 (fresh)"
                )
            return None
        path, state = found
        replay = None if replay_lost else read_replay(path, state)
        if replay_lost:
            say(f"checkpoint {path}: no intact replay left: resuming with an empty one")
        elif replay is None:
            log(f"checkpoint {path} carries no replay: resuming with an empty one")
        else:
            self.replay.load_state_dict(replay)
        self.load_state_dict(state)
        c = self.counters
        if replay is None and c.env_steps > 0:
            c.refill_until = max(c.refill_until, c.env_steps + self.cfg.learner.init_steps)
            log(
                f"no update before {c.refill_until:,} env steps: the replay refills with "
                f"{self.cfg.learner.init_steps:,} steps of the policy first (learner.init_steps)"
            )
        if state["agent"].get("slim"):
            log(
                f"checkpoint {path} is slim (a study's carry): the target networks start as "
                "the online ones and the optimisers' moments from zero"
            )
        if len(list_checkpoints(folder)) and self.resume_report:
            say(f"resumed from {path.name} (a fallback: see the lines above)")
        return path
