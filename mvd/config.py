"""Typed, frozen, validated configuration: one dataclass per role, composed in `RunConfig`.

The design in full: docs/design/mvd.config.md.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import itertools
import json
import re
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_type_hints

from mvd.envs.specs import TASKS, check_cameras, task_spec
from mvd.failures import check_schedule_cameras, parse_schedule
from mvd.suggest import did_you_mean

Base = Literal["sac_ae", "drq"]
Method = Literal["mvd", "mvd_shared_only", "randomised", "single", "vib"]
Variant = Literal["paper", "reference"]
Similarity = Literal["cosine", "bilinear", "bilinear_normalised"]
ActorHead = Literal["auto", "own", "shared"]
Render = Literal["fast", "paper"]
Device = Literal["cpu", "cuda"]
Precision = Literal["auto", "float32", "bfloat16"]
Codec = Literal["zstd", "lz4", "none"]
Mode = Literal["peer", "client", "router"]


CAMERA_SETS = """\
A camera set is cameras joined by '+' (first_person+third_person_side); a list of camera sets
separates them by ',' (all,each,first_person+third_person_side). Everywhere: flags, --set, TOML
(a TOML list may hold sets: ["all", "first_person+third_person_side"]). An option that takes one
set (--cameras) also reads the older a,b for a+b, and says so."""
"""The camera-set grammar (issue 32), one for every flag and file."""


class ConfigError(ValueError):
    """A config value is invalid. The message names the field, the value and what is allowed."""


def _fail(field_name: str, value: object, allowed: str) -> None:
    raise ConfigError(f"{field_name}={value!r} is invalid: allowed {allowed}")


def _choice(field_name: str, value: object, allowed: tuple[object, ...]) -> None:
    if value not in allowed:
        _fail(field_name, value, "one of " + ", ".join(repr(a) for a in allowed))


def _positive(field_name: str, value: float, *, zero_ok: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(field_name, value, "a number")
    if value < 0 or (value == 0 and not zero_ok):
        _fail(field_name, value, ">= 0" if zero_ok else "> 0")


def _unit(field_name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value <= 1:
        _fail(field_name, value, "a number in (0, 1]")


@dataclass(frozen=True)
class EnvConfig:
    task: str = "panda-reach"
    """Task name: panda-reach, panda-cube-grasp (Hsu et al.'s), panda-cube-grasp-shaped (our
    earlier variant), metaworld-soccer, metaworld-basketball, metaworld-pick-place,
    metaworld-peg-insert, smoke."""
    cameras: tuple[str, ...] = ()
    """Cameras the run trains on: one camera set, cameras joined by '+'
    (first_person+third_person_side; ',' between them is the older spelling, still read);
    empty = every camera of the task."""
    image_size: int = 84
    """Square image side in pixels, rendered straight at this size."""
    frame_stack: int = 1
    """Frames stacked per camera (oldest first): 1 for Panda, 3 for MetaWorld in the paper."""
    action_repeat: int = 1
    """Env steps per agent decision (the action applied k times, rewards summed)."""
    proprio: bool = False
    """Append hand xyz + gripper opening to z (the paper does on MetaWorld only)."""
    render: Render = "fast"
    """'fast' (low-poly Panda meshes; MuJoCo without shadows/reflections/MSAA) or 'paper' (the
    official look: stock meshes; MuJoCo default settings at 480px, area-resized)."""

    def __post_init__(self) -> None:
        _choice("env.task", self.task, tuple(TASKS))
        if any("+" in c for c in self.cameras):  # one camera set: a+b (CAMERA_SETS)
            split = tuple(p.strip() for c in self.cameras for p in c.split("+") if p.strip())
            object.__setattr__(self, "cameras", split)
        try:
            check_cameras(self.task, self.cameras)
        except ValueError as e:
            raise ConfigError(f"env.cameras={','.join(self.cameras)!r} is invalid: {e}") from None
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 512:
            _fail("env.image_size", self.image_size, "an integer in [16, 512]")
        if not isinstance(self.frame_stack, int) or not 1 <= self.frame_stack <= 16:
            _fail("env.frame_stack", self.frame_stack, "an integer in [1, 16]")
        if not isinstance(self.action_repeat, int) or not 1 <= self.action_repeat <= 16:
            _fail("env.action_repeat", self.action_repeat, "an integer in [1, 16]")
        _choice("env.render", self.render, get_args(Render))
        if self.proprio and task_spec(self.task).proprio_dim == 0:
            _fail("env.proprio", self.proprio, f"False for task {self.task!r} (it has no proprio)")


@dataclass(frozen=True)
class MVDConfig:
    variant: Variant = "paper"
    """'paper' (eqs. 3-6 as written) or 'reference' (what the official code does: EMA keys,
    one random positive camera, mean over the others)."""
    temperature: float = 0.1
    """InfoNCE temperature τ (not applied with similarity='bilinear': CURL's logits have none)."""
    similarity: Similarity = "cosine"
    """'cosine' (the paper), 'bilinear' (the ablation as CURL: unnormalised qᵀWk with a learned
    W from a random init) or 'bilinear_normalised' (qᵀWk on unit vectors, W from the identity:
    starts equal to cosine)."""
    shared_negatives: bool = True
    """Shared loss uses other timesteps' shared keys as negatives (ablation switch)."""
    private_negatives: bool = True
    """Shared loss uses the N private parts as negatives (ablation switch)."""
    weight: float = 1.0
    """Scale of L_MVD in L = L_RL + weight * L_MVD."""
    key_tau: float = 0.05
    """reference variant: EMA rate of the key encoders."""
    update_every: int = 1
    """Updates between MVD steps: 1 for the paper (every step), 2 in the reference code."""

    def __post_init__(self) -> None:
        _choice("agent.mvd.variant", self.variant, get_args(Variant))
        _choice("agent.mvd.similarity", self.similarity, get_args(Similarity))
        _positive("agent.mvd.temperature", self.temperature)
        _positive("agent.mvd.weight", self.weight, zero_ok=True)
        _unit("agent.mvd.key_tau", self.key_tau)
        if not isinstance(self.update_every, int) or self.update_every < 1:
            _fail("agent.mvd.update_every", self.update_every, "an integer >= 1")
        if not (self.shared_negatives or self.private_negatives):
            _fail(
                "agent.mvd.shared_negatives",
                self.shared_negatives,
                "True when private_negatives is False (the shared loss needs some negative)",
            )


@dataclass(frozen=True)
class AgentConfig:
    base: Base = "sac_ae"
    """Base RL algorithm: 'sac_ae' (SAC with an image decoder) or 'drq' (augmentation)."""
    method: Method = "mvd"
    """'mvd', 'mvd_shared_only', 'randomised' (MVD's encoders and camera sampling without the
    MVD loss), 'single' (one camera, one encoder), 'vib' (fused cameras, Hsu et al. 2022)."""
    mvd: MVDConfig = field(default_factory=MVDConfig)
    """MVD loss settings."""
    batch_size: int = 128
    """Transitions per update."""
    discount: float = 0.99
    """Discount factor γ."""
    lr: float = 1e-3
    """Adam learning rate of actor, critic, encoders and decoder."""
    alpha_lr: float = 1e-4
    """Adam learning rate of log α."""
    alpha_betas: tuple[float, float] = (0.5, 0.999)
    """Adam betas of log α (SAC-AE/DrQ)."""
    init_temperature: float = 0.1
    """Initial entropy temperature α₀."""
    critic_tau: float = 0.01
    """Polyak rate of the target critic."""
    encoder_tau: float = 0.05
    """Polyak rate of the target encoders (SAC-AE)."""
    target_update_every: int = 2
    """Updates between Polyak updates of the targets."""
    actor_update_every: int = 2
    """Updates between actor and α steps."""
    actor_log_std_min: float = -10.0
    """Lower bound of the actor's log-std."""
    actor_log_std_max: float = 2.0
    """Upper bound of the actor's log-std."""
    hidden_dim: int = 1024
    """Hidden units of actor and critic MLPs."""
    feature_dim: int = 50
    """Size of each of s and p (MVD) and of each camera's vector in VIB."""
    shared_only_dim: int = 0
    """Encoder width of mvd_shared_only and single (z = s): 0 = 2 * feature_dim, so that z is as
    wide as MVD's (s, p) and as the official single-camera configs' 100; feature_dim makes it
    as wide as MVD's shared part alone."""
    actor_head: ActorHead = "auto"
    """The actor's encoder head: 'own' (the actor has its own Linear + LayerNorm on the critic
    encoder's detached conv features, trained by the actor loss: SAC-AE's and the official
    single-camera baseline's), 'shared' (the actor reads the critic's z, detached: the official
    MVD code), 'auto' = own for single, shared for every multi-camera method."""
    num_filters: int = 32
    """Conv channels of the encoder."""
    num_conv_layers: int = 4
    """Conv layers of the encoder (first stride 2)."""
    decoder_weight_decay: float = 1e-7
    """SAC-AE: Adam weight decay of the decoder."""
    decoder_latent_lambda: float = 1e-6
    """SAC-AE: L2 penalty on the latent fed to the decoder."""
    decoder_update_every: int = 1
    """SAC-AE: updates between decoder steps."""
    drq_pad: int = 4
    """DrQ: random-shift padding in pixels."""
    drq_k: int = 2
    """DrQ: augmentations averaged in the target (K)."""
    drq_m: int = 2
    """DrQ: augmentations averaged in the Q loss (M)."""
    vib_beta: float = 1.0
    """VIB: weight β of the KL term (Hsu et al.'s `vib_kl_weight`, 1 in their config)."""
    device: Device = "cpu"
    """Torch device of the learner: 'cpu' or 'cuda'."""
    precision: Precision = "auto"
    """Autocast dtype of the conv/linear passes: 'float32', 'bfloat16', or 'auto': bfloat16 where
    the learner's hardware computes it fast (a CPU with AMX or AVX512-BF16, a GPU with bf16),
    else float32 (`mvd.kernels.resolve_precision`; the learner logs what it took)."""
    channels_last: bool = True
    """Keep images and convs in channels_last memory format."""
    threads: int = 0
    """torch intra-op threads for the learner; 0 = all cores."""

    def __post_init__(self) -> None:
        _choice("agent.base", self.base, get_args(Base))
        _choice("agent.method", self.method, get_args(Method))
        _choice("agent.device", self.device, get_args(Device))
        _choice("agent.precision", self.precision, get_args(Precision))
        _choice("agent.actor_head", self.actor_head, get_args(ActorHead))
        if self.actor_head == "own" and self.method not in ("single", "mvd_shared_only"):
            _fail(
                "agent.actor_head",
                self.actor_head,
                "'shared' or 'auto' for a method whose z has two parts (own: single, "
                "mvd_shared_only)",
            )
        if not isinstance(self.shared_only_dim, int) or self.shared_only_dim < 0:
            _fail("agent.shared_only_dim", self.shared_only_dim, "an integer >= 0")
        _positive("agent.vib_beta", self.vib_beta, zero_ok=True)
        for name in ("batch_size", "hidden_dim", "feature_dim", "num_filters", "num_conv_layers"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                _fail(f"agent.{name}", v, "an integer >= 1")
        for name in ("target_update_every", "actor_update_every", "decoder_update_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                _fail(f"agent.{name}", v, "an integer >= 1")
        for name in ("lr", "alpha_lr", "init_temperature"):
            _positive(f"agent.{name}", getattr(self, name))
        _unit("agent.discount", self.discount)
        _unit("agent.critic_tau", self.critic_tau)
        _unit("agent.encoder_tau", self.encoder_tau)
        if self.actor_log_std_min >= self.actor_log_std_max:
            _fail("agent.actor_log_std_min", self.actor_log_std_min, "< actor_log_std_max")
        if not isinstance(self.drq_pad, int) or self.drq_pad < 0:
            _fail("agent.drq_pad", self.drq_pad, "an integer >= 0")
        for name in ("drq_k", "drq_m"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                _fail(f"agent.{name}", v, "an integer >= 1")
        if not isinstance(self.threads, int) or self.threads < 0:
            _fail("agent.threads", self.threads, "an integer >= 0")


@dataclass(frozen=True)
class ActorConfig:
    num_actors: int = 2
    """Actor processes (one env each)."""
    chunk_steps: int = 10
    """Steps per transition chunk (a chunk is also sent at episode end)."""
    step_timeout_s: float = 60.0
    """An env step slower than this is a hung simulator: the actor restarts its env."""
    threads: int = 1
    """torch threads of each actor's local policy."""
    outbox_chunks: int = 1000
    """Chunks an actor keeps until the learner's checkpoint holds them (sent, to resend to a
    restarted learner; unsent, while the learner is unreachable). 300 s between checkpoints at
    30 env steps/s in 10-step chunks is 900. Cut off from the learner, an actor steps only while
    its unsent chunks fit: nothing stepped is dropped; past the bound a sent, unconfirmed chunk
    is forgotten first (counted: chunks_unconfirmed_dropped)."""
    outbox_mib: int = 512
    """The same bound in MiB of encoded chunks."""
    resync_wait_s: float = 60.0
    """How long an actor whose learner is back waits for its progress (what it has) before it
    sends only the chunks it holds unsent."""
    spool: bool = True
    """Keep the outbox on disk too (a file per chunk until the learner's checkpoint holds it):
    an actor started again after a crash or its host's restart sends its predecessor's chunks
    first, so a chunk the learner lacks does not die with the process that stepped it
    (actors/spool.py). A full disk keeps chunks in memory only (counted: spool_errors)."""
    spool_dir: str = ""
    """Where the spool lives: <spool_dir>/<run>/<actor>/; "" = the run folder's spool/<actor>/.
    With the run folder on shared storage, a folder on the actor host's own disk keeps the
    spool when the shared one fills up (the learner's checkpoints cannot be written then
    either, so that is when it is needed)."""

    def __post_init__(self) -> None:
        for name in ("outbox_chunks", "outbox_mib"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                _fail(f"actor.{name}", v, "an integer >= 1")
        _positive("actor.resync_wait_s", self.resync_wait_s)
        if not isinstance(self.num_actors, int) or not 0 <= self.num_actors <= 256:
            _fail("actor.num_actors", self.num_actors, "an integer in [0, 256]")
        if not isinstance(self.chunk_steps, int) or not 1 <= self.chunk_steps <= 1000:
            _fail("actor.chunk_steps", self.chunk_steps, "an integer in [1, 1000]")
        _positive("actor.step_timeout_s", self.step_timeout_s)
        if not isinstance(self.threads, int) or self.threads < 1:
            _fail("actor.threads", self.threads, "an integer >= 1")


@dataclass(frozen=True)
class LearnerConfig:
    init_steps: int = 1000
    """Env steps of uniform random actions (over all actors) before updates start."""
    replay_capacity: int = 100_000
    """Replay buffer capacity in transitions."""
    updates_per_step: float = 1.0
    """Update-to-data ratio after init_steps (the paper: 1)."""
    max_ahead: int = 200
    """Rate limiter: actors pause when env steps run this far ahead of updates / ratio."""
    weights_every: int = 10
    """Updates between weight broadcasts (actors act on weights about (w - 1) / 2 updates old)."""
    checkpoint_every_s: float = 300.0
    """Seconds between checkpoints."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk (the oldest are deleted)."""
    save_replay: bool = True
    """Checkpoints carry the replay buffer (frames zstd-compressed), so a resumed run is the
    same run; False: a resumed learner starts with an empty replay."""
    log_every: int = 50
    """Updates between progress rows and TensorBoard scalars."""
    prefetch: Literal["auto", "on", "off"] = "auto"
    """Sample the next batch and start its copy to the device right after an update is launched,
    while the device computes it (`learner.core.Learner.maybe_update`): 'auto' = on for
    agent.device='cuda' (pinned memory, a copy stream), off on the CPU (nothing to overlap)."""

    def __post_init__(self) -> None:
        for name in ("init_steps", "replay_capacity", "max_ahead", "weights_every"):
            v = getattr(self, name)
            if (
                not isinstance(v, int)
                or isinstance(v, bool)
                or v < (0 if name == "init_steps" else 1)
            ):
                _fail(
                    f"learner.{name}", v, "an integer >= " + ("0" if name == "init_steps" else "1")
                )
        _positive("learner.updates_per_step", self.updates_per_step)
        _positive("learner.checkpoint_every_s", self.checkpoint_every_s)
        if not isinstance(self.keep_checkpoints, int) or self.keep_checkpoints < 1:
            _fail("learner.keep_checkpoints", self.keep_checkpoints, "an integer >= 1")
        if not isinstance(self.log_every, int) or self.log_every < 1:
            _fail("learner.log_every", self.log_every, "an integer >= 1")
        if self.prefetch not in ("auto", "on", "off"):
            _fail("learner.prefetch", self.prefetch, "'auto', 'on' or 'off'")


@dataclass(frozen=True)
class EvaluatorConfig:
    camera_sets: tuple[str, ...] = ("all", "each")
    """Camera sets to evaluate, separated by ',': 'all', 'each' (every single camera), 'subsets'
    (every non-empty subset), 'none', or a set of cameras joined by '+'
    (all,first_person+third_person_side: two sets; first_person,third_person_side: two single
    cameras)."""
    eval_every: int = 5000
    """Env steps of learner progress between evaluations (Panda 5k, MetaWorld 20k)."""
    eval_episodes: int = 20
    """Deterministic episodes per evaluation."""
    fail_schedule: str = ""
    """Camera failures during each episode: '' (none), 'first_person@25' (first_person delivers
    no frames from decision 25 on), 'first_person@25-40,cam_b@10' (back at 40; several events),
    'random:p=0.02,seed=3' (each step each camera fails with probability p and recovers with
    probability r, default p). The last camera is never removed. Grammar: mvd/failures.py."""
    video_every: int = 4
    """Record the first episode of every k-th evaluation (the 1st, the (k+1)th, ...) and of the
    final one as runs/<run>/videos/<evaluator>-step<N>.mp4 (0 = no videos)."""

    def __post_init__(self) -> None:
        try:
            parse_schedule(self.fail_schedule)  # the camera names are checked by RunConfig
        except ValueError as e:
            raise ConfigError(
                f"evaluator.fail_schedule={self.fail_schedule!r} is invalid: {e}"
            ) from None
        if not self.camera_sets:
            _fail("evaluator.camera_sets", self.camera_sets, "at least one entry (or 'none')")
        if not isinstance(self.eval_every, int) or self.eval_every < 1:
            _fail("evaluator.eval_every", self.eval_every, "an integer >= 1")
        if not isinstance(self.eval_episodes, int) or self.eval_episodes < 1:
            _fail("evaluator.eval_episodes", self.eval_episodes, "an integer >= 1")
        if not isinstance(self.video_every, int) or self.video_every < 0:
            _fail("evaluator.video_every", self.video_every, "an integer >= 0 (0 = no videos)")


@dataclass(frozen=True)
class NetworkConfig:
    learner_mode: Mode = "router"
    """Zenoh mode of the learner's session: 'router' (default: it routes for everyone else on
    one machine, so no separate router is needed), or 'peer'/'client' behind a real router."""
    mode: Mode = "client"
    """Zenoh mode of every other role: 'client' (connects to the learner or a router)."""
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Endpoints the learner listens on."""
    connect: tuple[str, ...] = ()
    """Endpoints the other roles connect to (default: the learner's listen endpoints)."""
    codec: Codec = "zstd"
    """Frame compression on the wire: 'zstd' (level 1), 'lz4', 'none'. Always lossless."""
    access_control: bool = True
    """Per-role access control on one machine: `up` writes per-run credentials into
    <run>/access/ (mode 0600) and the learner's router admits only them, each role allowed
    exactly what protocol/keys.wiring() gives it (protocol/access.py); status, evaluate and
    serve --follow read them from the run folder (from another host: MVD_ACCESS_DIR, a copy of
    that folder). `false`: anyone who reaches the port may join and publish (a trusted
    network only). Processes started by hand (`learner`, `actor`) use MVD_ACCESS_DIR."""
    config_file: str = ""
    """A Zenoh json5 config file (TLS, auth: deploy/zenoh/); listen/connect above, when set,
    replace its endpoints (deploy/README.md). A relative path is from the working directory."""
    router_wait_s: float = 120.0
    """Seconds a role other than the learner waits for the learner's router when it starts
    (asking every half second) before it exits with an error: its supervisor (`up`) or engine
    starts it again. Once connected, a lost link is Zenoh's to restore (below)."""
    lease_ms: int = 10_000
    """Zenoh's lease (`transport/link/tx/lease`): a link silent this long is closed, so a
    partition or a frozen peer is noticed within it (the actor says "partitioned")."""
    reconnect_max_ms: int = 4_000
    """Zenoh's reconnect backoff (`connect/retry`): a client whose link closed tries again after
    1 s, doubling up to this; after a partition it is back within this of the link's return."""

    def __post_init__(self) -> None:
        _choice("network.mode", self.mode, get_args(Mode))
        _positive("network.router_wait_s", self.router_wait_s, zero_ok=True)
        if self.lease_ms < 100:
            _fail("network.lease_ms", self.lease_ms, "an int >= 100 (milliseconds)")
        if self.reconnect_max_ms < 1000:
            _fail("network.reconnect_max_ms", self.reconnect_max_ms, "an int >= 1000 (ms)")
        _choice("network.learner_mode", self.learner_mode, get_args(Mode))
        _choice("network.codec", self.codec, get_args(Codec))
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                _fail("network.listen/connect", ep, "Zenoh endpoints like tcp/127.0.0.1:7447")


WandbMode = Literal["online", "offline", "disabled"]


@dataclass(frozen=True)
class LoggingConfig:
    wandb: bool = False
    """Also log every TensorBoard scalar to Weights & Biases, same names, against env steps
    (the learner's run; needs `pip install '.[tracking]'`). TensorBoard always logs."""
    wandb_project: str = "mvd-cluster"
    """The W&B project; the W&B run is named and identified by run_id (a resume continues it)."""
    wandb_mode: WandbMode = "online"
    """'online', 'offline' (logs under <run>/wandb/, `wandb sync` uploads them later; no
    network) or 'disabled'. The WANDB_MODE environment variable wins over it."""

    def __post_init__(self) -> None:
        _choice("logging.wandb_mode", self.wandb_mode, get_args(WandbMode))
        if not self.wandb_project or "/" in self.wandb_project:
            _fail("logging.wandb_project", self.wandb_project, "a non-empty name without '/'")


@dataclass(frozen=True)
class RunConfig:
    run_id: str = "run"
    """Run name: the run folder is <runs-dir>/<run>/ and the key prefix mvd/<run>/."""
    seed: int = 0
    """Run seed; actor k uses seed + 1000 * (k + 1), evaluators seed + 10**6."""
    total_steps: int = 250_000
    """Env steps (over all actors) the run trains for."""
    runs_dir: str = "runs"
    """Folder that holds run folders."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Environment."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """Agent (learner's algorithm)."""
    actor: ActorConfig = field(default_factory=ActorConfig)
    """Actors."""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """Learner process."""
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)
    """Evaluators."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Zenoh network."""
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    """Experiment tracking beside the run folder's CSVs and TensorBoard."""

    def __post_init__(self) -> None:
        bad = set("*$/#?") | {" "}
        if not self.run_id or any(ch in bad for ch in self.run_id):
            _fail("run_id", self.run_id, "a non-empty name without '*', '$', '/', '#', '?', ' '")
        if not isinstance(self.seed, int) or self.seed < 0:
            _fail("seed", self.seed, "an integer >= 0")
        if not isinstance(self.total_steps, int) or self.total_steps < 1:
            _fail("total_steps", self.total_steps, "an integer >= 1")
        cams = train_cameras(self)
        if self.agent.method == "single" and len(cams) != 1:
            _fail("env.cameras", ",".join(cams), "exactly one camera for agent.method='single'")
        if self.agent.method in ("mvd", "mvd_shared_only", "randomised", "vib") and len(cams) < 2:
            _fail(
                "agent.method",
                self.agent.method,
                f"'single' when training on one camera ({','.join(cams)})",
            )
        try:
            check_schedule_cameras(parse_schedule(self.evaluator.fail_schedule), cams)
        except ValueError as e:
            raise ConfigError(
                f"evaluator.fail_schedule={self.evaluator.fail_schedule!r} is invalid: {e}"
            ) from None
        for cs in self.evaluator.camera_sets:
            if cs in ("all", "each", "subsets", "none"):
                continue
            try:
                sub = check_cameras(self.env.task, tuple(cs.split("+")))
            except ValueError as e:
                raise ConfigError(f"evaluator.camera_sets={cs!r} is invalid: {e}") from None
            if not set(sub) <= set(cams):
                _fail("evaluator.camera_sets", cs, f"subsets of the training cameras {cams}")

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunConfig:
        return _build(cls, data, "")


# -- derived values (functions of the config, never stored back into it) ------------------------


def train_cameras(cfg: RunConfig) -> tuple[str, ...]:
    """The cameras the run trains on: `env.cameras`, or every camera of the task."""
    return cfg.env.cameras or task_spec(cfg.env.task).cameras


def eval_camera_sets(cfg: RunConfig) -> list[tuple[str, ...]]:
    """The camera sets the evaluators own, expanded ('each' -> one set per camera, ...)."""
    cams = train_cameras(cfg)
    out: list[tuple[str, ...]] = []
    for cs in cfg.evaluator.camera_sets:
        if cs == "none":
            continue
        if cs == "all":
            new = [cams]
        elif cs == "each":
            new = [(c,) for c in cams]
        elif cs == "subsets":
            new = [
                tuple(c for k, c in enumerate(cams) if mask >> k & 1)
                for mask in range(1, 2 ** len(cams))
            ]
        else:
            new = [tuple(cs.split("+"))]
        out.extend(s for s in new if s not in out)
    return out


def camera_set_name(cameras: tuple[str, ...], all_cameras: tuple[str, ...]) -> str:
    """'all' for the full training set, else the cameras joined by '+'."""
    return (
        "all"
        if tuple(cameras) == tuple(all_cameras) and len(all_cameras) > 1
        else "+".join(cameras)
    )


def decisions_per_episode(cfg: RunConfig) -> int:
    """Agent decisions per episode after action repeat (the most, for a task that ends on
    success)."""
    return task_spec(cfg.env.task).episode_steps // cfg.env.action_repeat


SHORTEST_SUCCESS_EPISODE = 10
"""Decisions the replay may assume at least in an episode of a task that ends on success
(sizes its frame pool; a scripted Cube Grasping success takes 22-26 steps)."""


def min_decisions_per_episode(cfg: RunConfig) -> int:
    """A lower bound of an episode's decisions: the full length, unless the task can end early."""
    full = decisions_per_episode(cfg)
    if task_spec(cfg.env.task).ends_on_success:
        return min(full, SHORTEST_SUCCESS_EPISODE)
    return full


# -- presets: the paper's hyperparameter table ---------------------------------------------------

_METAWORLD: dict[str, Any] = {
    "env": {"frame_stack": 3, "action_repeat": 1, "proprio": True, "render": "paper"},
    "agent": {"base": "drq"},
    "evaluator": {"eval_every": 20_000},
    "total_steps": 2_000_000,
}


def merge_dicts(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_dicts(out[k], v)
        else:
            out[k] = v
    return out


_SMOKE: dict[str, Any] = {
    "env": {"task": "smoke", "image_size": 16},
    "agent": {
        "batch_size": 16,
        "hidden_dim": 32,
        "feature_dim": 8,
        "num_filters": 8,
        "num_conv_layers": 2,
        "precision": "float32",
        "threads": 1,  # tiny tensors: one thread beats two
        # 16-px maps: the plain NCHW convs beat the channels_last oneDNN kernels (11.3 vs
        # 13.6 ms per update, measured), as in the fp32 golden configs
        "channels_last": False,
    },
    "learner": {
        "init_steps": 100,
        "replay_capacity": 5_000,
        "weights_every": 10,
        "max_ahead": 50,
        "log_every": 10,
        "checkpoint_every_s": 30.0,
    },
    # No videos: encoding them was ~15 % of a smoke evaluator's CPU (tests that film
    # set evaluator.video_every)
    "evaluator": {"eval_every": 200, "eval_episodes": 2, "video_every": 0},
    "total_steps": 400,
}

PRESETS: dict[str, dict[str, Any]] = {
    # Panda: SAC with a decoder, 3 cameras, no frame stack, no proprio, 250k steps, eval every 5k.
    # Presets that reproduce the paper render its look (`render="paper"`); "fast" is for
    # demos and tests (`--set env.render=fast`).
    "panda-reach": {"env": {"task": "panda-reach", "render": "paper"}, "total_steps": 250_000},
    "panda-cube-grasp": {
        "env": {"task": "panda-cube-grasp", "render": "paper"},
        "total_steps": 250_000,
    },
    # MetaWorld: DrQ, 2 cameras, frame stack 3, proprio. The paper's "action repeat 2" only
    # relabelled the x-axis in the official code (its runs stepped every frame): the presets use a
    # real action repeat of 1 and count env steps, which is what the official runs did.
    "metaworld-soccer": {**_METAWORLD, "env": {**_METAWORLD["env"], "task": "metaworld-soccer"}},
    "metaworld-basketball": {
        **_METAWORLD,
        "env": {**_METAWORLD["env"], "task": "metaworld-basketball"},
    },
    "metaworld-pick-place": {
        **_METAWORLD,
        "env": {**_METAWORLD["env"], "task": "metaworld-pick-place"},
    },
    "metaworld-peg-insert": {
        **_METAWORLD,
        "env": {**_METAWORLD["env"], "task": "metaworld-peg-insert"},
    },
    # Tiny everything, for tests and CI: 16-px images, small nets, short budget.
    "smoke": _SMOKE,
    # The smoke task at a size that learns it within minutes on 2 CPU cores: the suite's
    # learning test (tests/test_learning.py) and the first part of `make demo`. Batch 64, MLPs
    # of 64, features 16, 16 filters, γ 0.9 (20-step episodes). Measured at 2,000-3,000 env
    # steps: MVD on both cameras 0.65-1.00 success on each camera alone, single cam_a 1.00; MVD
    # by 4,500 steps 0.90-1.00 on each (the learning test gives it 4,500).
    "smoke-learn": merge_dicts(
        _SMOKE,
        {
            "agent": {
                "batch_size": 64,
                "hidden_dim": 64,
                "feature_dim": 16,
                "num_filters": 16,
                "discount": 0.9,
            },
            "evaluator": {"eval_every": 500, "eval_episodes": 20},
            "total_steps": 3000,
        },
    ),
}


def preset(name: str, **overrides: Any) -> RunConfig:
    """The config of a preset, with nested dict overrides applied (e.g. env={"image_size": 32})."""
    if name not in PRESETS:
        raise ConfigError(
            f"preset={name!r} is invalid{did_you_mean([name], PRESETS)}: allowed "
            f"one of {', '.join(PRESETS)}"
        )
    return RunConfig.from_dict(merge_dicts(PRESETS[name], overrides))


# -- files and overrides -----------------------------------------------------------------------


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML (.toml) or YAML (.yaml/.yml) or JSON file into a nested dict.

    A file that does not parse raises `ConfigError` with one line "FILE:LINE:COL: problem"
    (the CLI prints it and exits 2).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text (byte {e.start})") from None
    if p.suffix == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(_toml_error(p, text, str(e))) from None
    if p.suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f"{p}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(p)
            problem = getattr(e, "problem", None) or str(e).splitlines()[0]
            context = getattr(e, "context", None)
            raise ConfigError(
                f"{where}: invalid YAML: {problem}" + (f" ({context})" if context else "")
            ) from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        return data
    if p.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{p}:{e.lineno}:{e.colno}: invalid JSON: {e.msg}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        return data
    raise ConfigError(f"config file {p}: allowed suffixes .toml, .yaml, .yml, .json")


def _toml_error(p: Path, text: str, message: str) -> str:
    """tomllib (Python 3.11) puts the position into its message only: "... (at line 2, column
    5)" or "... (at end of document)"."""
    m = re.fullmatch(r"(.*) \(at line (\d+), column (\d+)\)", message, re.DOTALL)
    if m:
        return f"{p}:{m[2]}:{m[3]}: invalid TOML: {m[1]}"
    m = re.fullmatch(r"(.*) \(at end of document\)", message, re.DOTALL)
    if m:
        lines = text.split("\n")
        return f"{p}:{len(lines)}:{len(lines[-1]) + 1}: invalid TOML: {m[1]} (at end of file)"
    return f"{p}: invalid TOML: {message}"


def apply_overrides(cfg: RunConfig, overrides: Mapping[str, Any]) -> RunConfig:
    """Apply dotted-key overrides (``{"agent.mvd.variant": "reference"}``) to a config.

    String values are parsed to the field's type ("32" -> 32, "a,b" -> ("a", "b")).
    """
    data = cfg.to_dict()
    for key, value in overrides.items():
        parts = key.split(".")
        node: dict[str, Any] = data
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ConfigError(f"{key}: unknown config section {part!r}")
            node = node[part]
        if parts[-1] not in node or isinstance(node[parts[-1]], dict):
            known = [k for k, v in node.items() if not isinstance(v, dict)]
            elsewhere = [p for p in _dotted(data) if p.rsplit(".", 1)[-1] == parts[-1]]
            here = [".".join([*parts[:-1], k]) for k in known]
            hint = (
                f" (did you mean {' or '.join(map(repr, elsewhere))}?)"
                if elsewhere
                else did_you_mean([key], here)
            )
            raise ConfigError(
                f"{key}: unknown config field{hint}; known fields here: {', '.join(known)}"
            )
        node[parts[-1]] = value
    return RunConfig.from_dict(data)


def _dotted(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every field's dotted name in a config dict (sections recursed)."""
    out: list[str] = []
    for k, v in data.items():
        out += _dotted(v, f"{prefix}{k}.") if isinstance(v, Mapping) else [prefix + k]
    return out


def save_config(cfg: RunConfig, path: str | Path) -> None:
    """Write `cfg` as JSON, atomically (`mvd.runlog.write_json`): the run's processes read
    config.json while a (re)starting learner writes it."""
    from mvd.runlog import write_json

    write_json(path, cfg.to_dict())


def write_config_file(cfg: RunConfig, path: str | Path) -> None:
    """Write `cfg` in the format its suffix names (.toml, .yaml/.yml, .json), as
    `load_config_file` reads it back: `--config` on the file gives the same config."""
    p = Path(path)
    data = cfg.to_dict()
    if p.suffix == ".toml":
        import tomli_w

        text = tomli_w.dumps(data)
    elif p.suffix in (".yaml", ".yml"):
        import yaml

        text = yaml.safe_dump(data, sort_keys=False)
    elif p.suffix == ".json":
        text = json.dumps(data, indent=2) + "\n"
    else:
        raise ConfigError(
            f"--out={str(p)!r} is invalid: allowed suffixes .toml, .yaml, .yml, .json"
        )
    p.write_text(text)


@dataclass(frozen=True)
class FieldInfo:
    """One config field as `config --fields` and docs/config.md list it."""

    name: str
    """Dotted, as `--set` takes it."""
    type: str
    default: str
    """The default of a config built from nothing (a preset changes some of them)."""
    doc: str


def _type_name(tp: Any) -> str:
    args = get_args(tp)
    if getattr(tp, "__origin__", None) is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if args:
        inner = ", ".join("..." if a is Ellipsis else _type_name(a) for a in args)
        origin = getattr(tp, "__origin__", tp)
        if type(tp).__name__ == "UnionType" or origin is typing.Union:
            return " | ".join(_type_name(a) for a in args)
        return f"{getattr(origin, '__name__', str(origin))}[{inner}]"
    return getattr(tp, "__name__", str(tp)).replace("NoneType", "None")


def config_fields(cls: type | None = None, prefix: str = "") -> list[FieldInfo]:
    """Every field of the config, depth first, in the order the dataclasses declare them."""
    cls = RunConfig if cls is None else cls
    hints = get_type_hints(cls)
    out: list[FieldInfo] = []
    for f in fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += config_fields(tp, f"{prefix}{f.name}.")  # type: ignore[arg-type]
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "(required)"
        shown = ",".join(map(str, default)) if isinstance(default, tuple | list) else default
        doc = " ".join(field_doc(cls, f.name).split())
        out.append(FieldInfo(prefix + f.name, _type_name(tp), str(shown), doc))
    return out


def fields_markdown() -> str:
    """docs/config.md: every field with its type, default and docstring (`config --fields`)."""
    lines = [
        "# Config fields",
        "",
        "Generated by `mvd-cluster config --fields` from mvd/config.py (a test checks it is "
        "current). A run's config is built in this order, each step over the one before: the "
        "defaults below < the preset (`--preset`, `mvd-cluster presets`) < the `--config` file "
        "(TOML, YAML or JSON) < each `--set FIELD=VALUE` < the named options (`--steps`, "
        "`--cameras`, ...). `mvd-cluster config [options] --out run.toml` writes the result, "
        "and `--config run.toml` reads it back unchanged.",
        "",
        "| field | type | default | what |",
        "|---|---|---|---|",
    ]
    for f in config_fields():
        doc = f.doc.replace("|", "\\|")
        default = f.default.replace("|", "\\|") if f.default != "" else "''"
        kind = f.type.replace("|", "\\|")
        lines.append(f"| `{f.name}` | {kind} | `{default}` | {doc} |")
    return "\n".join(lines) + "\n"


def field_doc(cls: type, name: str) -> str:
    """The docstring written under a dataclass field (used for --help)."""
    return _field_docs(cls.__module__).get(cls.__qualname__, {}).get(name, "")


@functools.cache
def _field_docs(module: str) -> dict[str, dict[str, str]]:
    """{class name: {field: docstring}} of a module's top-level classes, from one parse of its
    source (every CLI process builds its options' help from these)."""
    import inspect
    import sys

    tree = ast.parse(inspect.getsource(sys.modules[module]))
    docs: dict[str, dict[str, str]] = {}
    for cls in tree.body:
        if not isinstance(cls, ast.ClassDef):
            continue
        fields = docs[cls.name] = {}
        for prev, node in itertools.pairwise(cls.body):
            if (
                isinstance(prev, ast.AnnAssign)
                and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)
            ):
                fields[prev.target.id] = " ".join(node.value.value.split())
    return docs


T = TypeVar("T")


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a mapping, got {data!r}")
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ConfigError(
            f"unknown config field(s) {', '.join(prefix + u for u in sorted(unknown))}"
            f"{did_you_mean(sorted(unknown), names)}; known: {', '.join(sorted(names))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, prefix + name)
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, name: str) -> Any:
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return _build(tp, value, name + ".")
    origin = getattr(tp, "__origin__", None)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in (s.strip() for s in value.split(",")) if v]
        if not isinstance(value, list | tuple):
            _fail(name, value, "a list")
        args = get_args(tp)
        elem = args[0] if args else str
        return tuple(_coerce(elem, v, name) for v in value)
    if tp is bool:
        if isinstance(value, str):
            low = value.lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            _fail(name, value, "true or false")
        return value
    if tp is int and isinstance(value, str):
        try:
            return int(value.replace("_", ""))
        except ValueError:
            _fail(name, value, "an integer")
    if tp is float:
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                _fail(name, value, "a number")
        if isinstance(value, int) and not isinstance(value, bool):
            return float(value)
    return value


__all__ = [
    "PRESETS",
    "ActorConfig",
    "AgentConfig",
    "ConfigError",
    "EnvConfig",
    "EvaluatorConfig",
    "LearnerConfig",
    "LoggingConfig",
    "MVDConfig",
    "NetworkConfig",
    "RunConfig",
    "apply_overrides",
    "camera_set_name",
    "decisions_per_episode",
    "eval_camera_sets",
    "field_doc",
    "load_config_file",
    "min_decisions_per_episode",
    "preset",
    "save_config",
    "train_cameras",
]
