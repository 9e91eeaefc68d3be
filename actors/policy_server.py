"""The policy server: a trained policy answering single observations over Zenoh, for robots.

The design in full: docs/design/actors.policy_server.md.
"""

from __future__ import annotations

import collections
import hashlib
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvd.agents import Policy
from mvd.checkpoint import CheckpointError, find_checkpoint
from mvd.config import RunConfig, train_cameras
from mvd.envs import obs_spec_of
from mvd.export import (
    BEST_POLICY_FILE,
    CONFIG_FILE,
    POLICY_FILE,
    PolicyFileError,
    Provenance,
    is_policy_dir,
    policy_from,
    read_best_policy,
    read_policy_dir,
)
from protocol import keys
from protocol.codec import DecodeError, Limits, MiB, decode, encode
from protocol.messages import ActReply, ActRequest, Weights
from protocol.receive import ReceiveCounters, receive
from protocol.transport import Transport
from protocol.trust import learner_message_ok
from protocol.zenoh_transport import ZenohSettings, ZenohTransport

log = logging.getLogger("mvd.policy_server")
SERVER_ID = "policy-server"
DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
STATUS_EVERY_S = 0.5
LOG_EVERY_S = 30.0
LATENCY_WINDOW = 1000
EMPTY_ACTION = np.zeros(0, np.float32)


@dataclass(frozen=True)
class LoadedPolicy:
    policy: Policy
    cfg: RunConfig
    version: int
    """The checkpoint's `counters.policy_version` (the exported or best policy's version)."""
    path: Path | None
    """The checkpoint file, best-policy file or exported folder (None: a state in memory)."""
    provenance: Provenance | None = None
    """Where the weights came from (run, version, env steps, the evaluation that chose them)."""


def policy_from_state(state: Mapping[str, Any], path: Path | None = None) -> LoadedPolicy:
    """Encoders + actor of a learner checkpoint state (`learner.core.Learner.state_dict()` plus
    "config"); the critic, decoder and optimisers are not loaded."""
    where = str(path) if path else "checkpoint"
    if "config" not in state or "agent" not in state:
        raise CheckpointError(f"{where} lacks 'config' or 'agent': not a learner checkpoint")
    cfg = RunConfig.from_dict(state["config"])
    modules = state["agent"]["modules"]
    policy = Policy(cfg.agent, obs_spec_of(cfg.env), seed=cfg.seed)
    tensors = {f"{part}.{k}": v for part in ("encoders", "actor") for k, v in modules[part].items()}
    try:
        policy.load_tensors(tensors)
    except ValueError as e:
        raise CheckpointError(f"{where} does not match its own config: {e}") from None
    counters = state.get("counters", {})
    version = int(counters.get("policy_version", 0))
    prov = Provenance(
        source="checkpoint",
        run_id=cfg.run_id,
        policy_version=version,
        env_steps=int(counters.get("env_steps", 0)),
        updates=int(counters.get("updates", 0)),
        path=str(path or ""),
    )
    return LoadedPolicy(policy, cfg, version, path, prov)


def fresh_policy(cfg: RunConfig) -> LoadedPolicy:
    """A run's policy before its first weights: version 0 (the learner's initial networks are
    drawn from the same seed, but only its broadcasts say so)."""
    return LoadedPolicy(Policy(cfg.agent, obs_spec_of(cfg.env), seed=cfg.seed), cfg, 0, None)


def tensor_mismatch(policy: Policy, cfg: RunConfig) -> str:
    """ "" if the weights of run `cfg` load into `policy` (same tensor names and shapes), else
    what differs."""
    want = {k: tuple(v.shape) for k, v in fresh_policy(cfg).policy.tensors().items()}
    have = {k: tuple(v.shape) for k, v in policy.tensors().items()}
    if want == have:
        return ""
    diff = sorted(k for k in want.keys() | have.keys() if want.get(k) != have.get(k))
    shown = ", ".join(f"{k} {have.get(k, '-')} vs {want.get(k, '-')}" for k in diff[:3])
    return f"{len(diff)} tensors differ from the run's ({shown}{', ...' if len(diff) > 3 else ''})"


LoadError = (CheckpointError, PolicyFileError)
"""What `load_policy` raises for a path that holds no usable policy (the message says why)."""


def best_policy_file(path: Path) -> Path | None:
    """The best-policy file of a run folder (or of its checkpoints folder), if it has one."""
    for folder in (path / "checkpoints", path):
        if (folder / BEST_POLICY_FILE).is_file():
            return folder / BEST_POLICY_FILE
    return None


def load_policy(path: Path, *, best: bool = False) -> LoadedPolicy:
    """The policy at `path`: an exported folder (`mvd-cluster export`), a best-policy or
    checkpoint file, or a run folder (or its checkpoints folder): its best policy with
    `best=True` when it has one, else its newest readable checkpoint. Raises one of
    `LoadError` naming the path."""
    path = Path(path)
    if is_policy_dir(path):
        d = read_policy_dir(path)
        policy = policy_from(d.cfg, d.spec, d.tensors, where=path)
        return LoadedPolicy(policy, d.cfg, d.provenance.policy_version, path, d.provenance)
    best_file = best_policy_file(path) if best and path.is_dir() else None
    if path.suffix == ".safetensors" and path.is_file():
        best_file = path
    if best_file is not None:
        cfg, tensors, prov = read_best_policy(best_file)
        policy = policy_from(cfg, obs_spec_of(cfg.env), tensors, where=best_file)
        return LoadedPolicy(policy, cfg, prov.policy_version, best_file, prov)
    looks_exported = any((path / n).is_file() for n in (CONFIG_FILE, POLICY_FILE))
    if path.is_dir() and looks_exported and not (path / "checkpoints").is_dir():
        read_policy_dir(path)  # half an exported folder: raises, saying what it lacks
    file, state = find_checkpoint(path, log=log.warning)
    return policy_from_state(state, file)


class _BadRequestError(Exception):
    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class ServerCounters:
    requests: int = 0
    replies: int = 0
    """Requests answered with an action."""
    errors: dict[str, int] = field(default_factory=dict)
    """Reason -> requests answered with an error."""
    last_cameras: tuple[str, ...] = ()
    latencies_ms: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=LATENCY_WINDOW)
    )
    """handle() times of the latest requests."""
    weights_loaded: int = 0
    """Weight sets swapped in (`load_weights`)."""
    weights_dropped: int = 0
    """Weight sets a `WeightsFollower` received and dropped (undecodable, other tensors)."""
    weights_superseded: int = 0
    """Weight sets a newer broadcast replaced before the follower read them (not drops)."""
    following: str = ""
    """The run whose weights a `WeightsFollower` loads ("" : none)."""

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    def p50_ms(self) -> float:
        return float(np.median(self.latencies_ms)) if self.latencies_ms else 0.0


def request_generator(
    frames: Mapping[str, np.ndarray], proprio: np.ndarray | None, *, device: torch.device
) -> torch.Generator:
    """A generator seeded by a hash (BLAKE2b) of the cameras' names and frames and the proprio:
    a deterministic request's camera pair is a function of what it carries."""
    h = hashlib.blake2b(digest_size=8)
    for cam in sorted(frames):
        h.update(cam.encode() + b"\0")
        h.update(np.ascontiguousarray(frames[cam]).tobytes())
    if proprio is not None:
        h.update(np.ascontiguousarray(proprio, np.float32).tobytes())
    g = torch.Generator(device=device)
    g.manual_seed(int.from_bytes(h.digest(), "little") & (2**63 - 1))
    return g


class PolicyServer:
    """Answers `ActRequest` payloads with `ActReply` payloads (see the module docstring)."""

    def __init__(
        self,
        policy: Policy,
        *,
        run_id: str,
        version: int,
        sender: str = SERVER_ID,
    ) -> None:
        self.policy = policy
        self.spec = policy.spec
        self.run_id = keys.check_name(run_id, "run id")
        self.version = version
        self.sender = keys.check_name(sender, "sender")
        self.counters = ServerCounters()
        # Frames of a wrong shape up to 16x (or 1 MiB) are decoded, to say what is wrong with
        # them; anything bigger is refused before it is decompressed.
        max_frame = max(16 * int(np.prod(self.spec.image_shape)), MiB)
        n = len(self.spec.cameras)
        self.limits = Limits(
            cameras=frozenset(self.spec.cameras),
            max_cameras=n,
            max_frame_bytes=max_frame,
            max_decoded_bytes=n * max_frame + MiB,
            max_payload_bytes=n * max_frame + MiB,
        )
        self._lock = threading.Lock()  # Zenoh may call handle() from several threads
        self._load_lock = threading.Lock()  # one load into the spare at a time
        self._spare: Policy | None = None
        self._seq = 0

    def load_weights(self, tensors: Mapping[str, np.ndarray], version: int) -> None:
        """Serve `tensors` (`Policy.tensors()` names) as policy `version` from the next request.

        They are loaded into a spare copy of the networks while requests go on; only the swap
        waits for the request in progress (never a request answered by half old, half new
        weights). ValueError for unknown names or wrong shapes: the served policy is untouched.
        The act RNG carries on across swaps (the spare takes the served policy's generator).
        """
        with self._load_lock:
            if self._spare is None:
                p = self.policy
                self._spare = Policy(p.cfg, self.spec, seed=0, device=p.device)
            self._spare.load_tensors(tensors)  # checks every name and shape before copying
            with self._lock:
                served, self._spare = self._spare, self.policy
                served.generator = self._spare.generator
                self.policy, self.version = served, version
                self.counters.weights_loaded += 1

    def handle(self, request: bytes) -> bytes:
        """The encoded `ActReply` to one encoded `ActRequest`; never raises."""
        t0 = time.perf_counter()
        with self._lock:
            self.counters.requests += 1
            try:
                action, cameras = self._act(request)
                reply = self._reply(action=action, cameras_used=cameras)
                self.counters.replies += 1
                self.counters.last_cameras = cameras
            except _BadRequestError as e:
                reply = self._error(e.reason, str(e))
            except Exception as e:  # a bug must not take the server down: answer and log
                log.exception("policy server: request failed")
                reply = self._error("internal", f"internal error: {type(e).__name__}: {e}")
            self.counters.latencies_ms.append((time.perf_counter() - t0) * 1e3)
            return reply

    def _act(self, payload: bytes) -> tuple[np.ndarray, tuple[str, ...]]:
        try:
            req = decode(payload, limits=self.limits, expected_run=self.run_id, expect=ActRequest)
        except DecodeError as e:
            raise _BadRequestError(e.reason, str(e)) from None
        want = self.spec.image_shape
        for cam, frame in req.frames.items():
            if frame.shape != want:
                raise _BadRequestError(
                    "bad_shape",
                    f"frames[{cam!r}] has shape {frame.shape}; this policy takes uint8 {want} "
                    f"per camera (3 * frame_stack {self.spec.frame_stack}, H, W)",
                )
        p_dim = self.spec.proprio_dim
        if p_dim and req.proprio is None:
            raise _BadRequestError(
                "bad_proprio", f"missing proprio: this policy needs float32 ({p_dim},)"
            )
        if not p_dim and req.proprio is not None:
            raise _BadRequestError("bad_proprio", "this policy takes no proprio: send proprio=None")
        if req.proprio is not None and req.proprio.shape != (p_dim,):
            raise _BadRequestError(
                "bad_proprio", f"proprio has shape {req.proprio.shape}, expected ({p_dim},)"
            )
        cameras = tuple(c for c in self.spec.cameras if c in req.frames)
        # decoded arrays are read-only views of the payload: torch wants writable ones
        frames = {c: np.array(f) for c, f in req.frames.items()}
        proprio = None if req.proprio is None else np.array(req.proprio)
        own = self.policy.generator
        if req.deterministic:  # the same frames, the same camera pair, the same action
            self.policy.generator = request_generator(frames, proprio, device=own.device)
        try:
            with torch.no_grad():
                action = self.policy.act(
                    frames, proprio, cameras=cameras, deterministic=req.deterministic
                )
        finally:
            self.policy.generator = own
        return np.asarray(action, np.float32), cameras

    def _reply(self, **fields: Any) -> bytes:
        self._seq += 1
        return encode(
            ActReply(
                run_id=self.run_id,
                sender=self.sender,
                seq=self._seq,
                policy_version=self.version,
                **fields,
            )
        )

    def _error(self, reason: str, message: str) -> bytes:
        self.counters.errors[reason] = self.counters.errors.get(reason, 0) + 1
        log.debug("bad request (%s): %s", reason, message)
        return self._reply(action=EMPTY_ACTION, error=message)


class WeightsFollower:
    """Keeps a `PolicyServer` on the newest weights of a live run, as an actor's inbox does.

        follower = WeightsFollower(server, transport, cfg)   # transport: a client of the run
        while not stop.is_set():
            follower.poll(wait_s=0.05)                       # or: follower.run(stop), a thread

    Until the first broadcast arrives it asks the learner's latest-weights queryable every
    `fetch_every_s` (a server started mid-run acts on the current policy at once). Of what
    arrived it loads the newest only, even with a lower version than the served one (a restarted
    learner resumes from its checkpoint). Undecodable weights and weights that do not fit the
    served networks, and weights not sent by the learner, are counted in `counters.dropped`
    (reasons: the `DecodeError` reasons, "bad_tensors", "not_from_learner") with a log line at
    most every 10 s per reason; broadcasts a newer one replaced while the follower was busy, in
    `counters.superseded`.
    """

    def __init__(
        self,
        server: PolicyServer,
        transport: Transport,
        cfg: RunConfig,
        *,
        fetch_every_s: float = 2.0,
        fetch_timeout_s: float = 5.0,
    ) -> None:
        self.server = server
        self.transport = transport
        self.run_id = cfg.run_id
        self.total_steps = cfg.total_steps
        self.limits = Limits(cameras=frozenset(train_cameras(cfg)))
        self.counters = ReceiveCounters()
        self.fetch_every_s, self.fetch_timeout_s = fetch_every_s, fetch_timeout_s
        self.broadcast_seen = False
        self._last_fetch = -float("inf")
        self.sub = transport.subscribe(keys.weights_key(self.run_id), maxsize=4, newest_wins=True)
        server.counters.following = self.run_id

    def poll(self, wait_s: float = 0.0) -> bool:
        """Load the newest weights received (or fetched); True if a new set was swapped in."""
        if wait_s and not len(self.sub):
            time.sleep(wait_s)
        newest: Weights | None = None
        for msg in receive(self.sub, self.limits, self.run_id, self.counters, expect=Weights):
            if self._trusted(msg):
                newest = msg
        if newest is not None:
            self.broadcast_seen = True
        elif not self.broadcast_seen and time.monotonic() - self._last_fetch >= self.fetch_every_s:
            self._last_fetch = time.monotonic()
            newest = self._fetch_latest()
        loaded = newest is not None and self._load(newest)
        self.server.counters.weights_dropped = self.counters.total_dropped
        self.server.counters.weights_superseded = self.counters.superseded
        return loaded

    def _fetch_latest(self) -> Weights | None:
        payload = self.transport.get(
            keys.latest_weights_key(self.run_id), timeout=self.fetch_timeout_s
        )
        if payload is None:
            return None  # no learner yet: its first broadcast (or the next fetch) will come
        try:
            msg = decode(payload, limits=self.limits, expected_run=self.run_id, expect=Weights)
        except DecodeError as e:
            self.counters.drop(e.reason, f"latest weights: {e}")
            return None
        return msg if self._trusted(msg) else None

    def _trusted(self, w: Weights) -> bool:
        """Only the learner's weights are served ("not_from_learner" otherwise, counted)."""
        return learner_message_ok(w, self.counters, total_steps=self.total_steps)

    def _load(self, w: Weights) -> bool:
        if w.policy_version == self.server.version and self.server.counters.weights_loaded:
            return False  # the set we serve (a fetch and a broadcast of the same version)
        try:
            self.server.load_weights(w.tensors, w.policy_version)
        except (ValueError, RuntimeError) as e:
            self.counters.drop("bad_tensors", f"weights v{w.policy_version}: {e}")
            return False
        log.info("serving policy v%d of run %s", w.policy_version, self.run_id)
        return True

    def run(self, stop: threading.Event) -> None:
        """`poll` until `stop` is set (the body of `serve`'s follower thread)."""
        while not stop.is_set():
            try:
                self.poll(wait_s=0.05)
            except Exception:  # a bug here must not stop the serving
                log.exception("weights follower: poll failed")
                stop.wait(1.0)

    def close(self) -> None:
        self.sub.close()


def status_text(server: PolicyServer, where: str) -> str:
    c = server.counters
    errors = ", ".join(f"{k} {v}" for k, v in sorted(c.errors.items())) or "none"
    follow = (
        f"; following {c.following}: {c.weights_loaded} weight sets loaded, "
        f"{c.weights_dropped} dropped, {c.weights_superseded} superseded"
        if c.following
        else ""
    )
    return (
        f"policy server {server.run_id} (policy v{server.version}) on {where}: "
        f"{c.requests} requests, {c.replies} actions, errors: {errors}; "
        f"p50 {c.p50_ms():.2f} ms; last cameras {'+'.join(c.last_cameras) or '-'}{follow}"
    )


def serve(
    server: PolicyServer,
    transport: Transport,
    stop: threading.Event,
    *,
    where: str = "",
    console: Any = None,
    follower: WeightsFollower | None = None,
) -> ServerCounters:
    """Answer `keys.policy_act_key(server.run_id)` on `transport` until `stop` is set; with a
    `follower`, its `run` in a thread meanwhile (weights swapped in between requests).

    With a rich `console` on a terminal a live status line is shown; otherwise a log line every
    `LOG_EVERY_S` while requests come in.
    """
    key = keys.policy_act_key(server.run_id)
    queryable = transport.declare_queryable(key, server.handle)
    token = transport.declare_token(keys.alive_key(server.run_id, "policy_server", server.sender))
    log.info("serving %s (policy v%d) on %s", key, server.version, where or "the transport")
    follow_stop = threading.Event()
    thread = None
    if follower is not None:
        thread = threading.Thread(
            target=follower.run, args=(follow_stop,), name="weights-follower", daemon=True
        )
        thread.start()
    try:
        if console is not None and console.is_terminal:
            with console.status(status_text(server, where)) as line:
                while not stop.wait(STATUS_EVERY_S):
                    line.update(status_text(server, where))
        else:
            last_logged, last_count = time.monotonic(), 0
            while not stop.wait(STATUS_EVERY_S):
                now = time.monotonic()
                if now - last_logged >= LOG_EVERY_S and server.counters.requests != last_count:
                    log.info(status_text(server, where))
                    last_logged, last_count = now, server.counters.requests
    finally:
        follow_stop.set()
        if thread is not None and follower is not None:
            thread.join(follower.fetch_timeout_s + 5.0)  # a fetch in flight ends by its timeout
            follower.close()
        queryable.close()
        token.close()
    log.info("stopped: %s", status_text(server, where))
    return server.counters


def run_policy_server(
    server: PolicyServer,
    settings: ZenohSettings,
    stop: threading.Event,
    *,
    console: Any = None,
    follower: WeightsFollower | None = None,
) -> ServerCounters:
    """Open the session of `settings`, serve until `stop`, close (bounded in time). The
    `follower`'s own transport (a client of the run) is the caller's to close."""
    transport = ZenohTransport(settings)
    try:
        where = ", ".join(settings.listen)
        return serve(server, transport, stop, where=where, console=console, follower=follower)
    finally:
        transport.close()


__all__ = [
    "DEFAULT_LISTEN",
    "LoadError",
    "LoadedPolicy",
    "PolicyServer",
    "ServerCounters",
    "WeightsFollower",
    "best_policy_file",
    "fresh_policy",
    "load_policy",
    "policy_from_state",
    "run_policy_server",
    "serve",
    "status_text",
    "tensor_mismatch",
]
