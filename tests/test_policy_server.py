"""The policy server: `PolicyServer.handle` without a network, the client over an in-process
transport, and `mvd-cluster serve` in its own process answering over real Zenoh."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from cluster_helpers import cli_here

from actors.policy_server import (
    LoadedPolicy,
    PolicyServer,
    fresh_policy,
    load_policy,
    policy_from_state,
    request_generator,
)
from mvd.agents import make_agent
from mvd.checkpoint import CheckpointError, save_checkpoint
from mvd.config import RunConfig, preset
from mvd.envs import make_from_config, obs_spec, obs_spec_of
from protocol import ActReply, ActRequest, InProcessTransport, ZenohSettings, decode, encode, keys
from protocol.messages import SCHEMA_VERSION
from protocol.policy_client import PolicyClient, PolicyReplyError, PolicyTimeoutError

REPO = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).with_name("mvd-cluster")
RUN = "srv"
VERSION = 3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def smoke_cfg(tmp_path: Path, **over: Any) -> RunConfig:
    return preset("smoke", run_id=RUN, runs_dir=str(tmp_path), **over)


def checkpoint_state(cfg: RunConfig) -> dict[str, Any]:
    agent = make_agent(cfg.agent, obs_spec_of(cfg.env), seed=cfg.seed)
    return {
        "agent": agent.state_dict(),
        "counters": {"env_steps": 0, "updates": 0, "policy_version": VERSION},
        "config": cfg.to_dict(),
    }


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """runs/srv/ with one checkpoint of a freshly initialised smoke agent."""
    runs = tmp_path_factory.mktemp("runs")
    cfg = smoke_cfg(runs)
    save_checkpoint(runs / RUN / "checkpoints", 0, checkpoint_state(cfg), keep=3)
    return runs / RUN


def frames(seed: int, cams: tuple[str, ...] = ("cam_a", "cam_b")) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, (3, 16, 16), dtype=np.uint8) for c in cams}


def request(f: dict[str, np.ndarray], proprio: np.ndarray | None = None, run: str = RUN) -> bytes:
    return encode(ActRequest(run_id=run, sender="robot", seq=0, frames=f, proprio=proprio))


def reply_of(payload: bytes) -> ActReply:
    r = decode(payload, expected_run=RUN, expect=ActReply)
    assert isinstance(r, ActReply)
    return r


def raw_request(frames_map: dict[str, Any], **fields: Any) -> bytes:
    """An ActRequest payload built by hand (what a buggy or hostile client could send)."""
    body = {
        "schema_version": SCHEMA_VERSION,
        "run_id": RUN,
        "sender": "robot",
        "seq": 0,
        "frames": frames_map,
        "proprio": None,
        "deterministic": True,
        **fields,
    }
    return b"MVD\x06" + msgpack.packb(body, use_bin_type=True)


# ---- loading ---------------------------------------------------------------------------------


def test_spec_from_the_config_matches_the_env(tmp_path: Path) -> None:
    """The learner and the policy server size their networks from the config alone: for the
    smoke variants (every paper preset: tests/test_envs.py, which builds their envs anyway)."""
    cfgs = [smoke_cfg(tmp_path), smoke_cfg(tmp_path, env={"proprio": True, "frame_stack": 2})]
    for cfg in cfgs:
        env = make_from_config(cfg.env, seed=0, task_seed=cfg.seed)
        assert obs_spec_of(cfg.env) == obs_spec(env), cfg.env.task
        env.close()


def test_load_policy_from_a_run_folder_or_a_file(run_folder: Path) -> None:
    a = load_policy(run_folder)
    assert a.version == VERSION and a.cfg.run_id == RUN and a.path is not None
    b = load_policy(a.path)
    f = frames(0, ("cam_a",))
    np.testing.assert_array_equal(
        a.policy.act(f, cameras=("cam_a",), deterministic=True),
        b.policy.act(f, cameras=("cam_a",), deterministic=True),
    )
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        load_policy(run_folder.parent)
    with pytest.raises(CheckpointError, match="neither"):
        load_policy(run_folder / "nope.pt")


# ---- handle(): no network --------------------------------------------------------------------


def same(served: np.ndarray, local: np.ndarray) -> None:
    """The same action from another process: equal up to float rounding (the two processes may
    run torch with different thread counts, which reorders the conv sums)."""
    np.testing.assert_allclose(served, local, rtol=0, atol=1e-5)


def act_as_served(
    loaded: LoadedPolicy, f: dict[str, np.ndarray], cams: tuple[str, ...] | None = None
) -> np.ndarray:
    """The local action of a deterministic request: the camera pair drawn from the generator
    the server seeds with the request's frames (`request_generator`)."""
    p = loaded.policy
    own, p.generator = p.generator, request_generator(f, None, device=p.generator.device)
    try:
        return p.act(
            f, cameras=cams or tuple(c for c in p.spec.cameras if c in f), deterministic=True
        )
    finally:
        p.generator = own


def test_deterministic_requests_give_the_same_action_for_the_same_frames() -> None:
    # three cameras: the pair i, j is a real draw (issue 16: it came from one generator shared
    # by every request, so the same frames got another action after other requests)
    cfg = preset("panda-reach", run_id=RUN, env={"image_size": 48})
    loaded = fresh_policy(cfg)
    spec = loaded.policy.spec
    assert len(spec.cameras) == 3
    rng = np.random.default_rng(0)

    def some_frames() -> dict[str, np.ndarray]:
        return {c: rng.integers(0, 256, spec.image_shape, dtype=np.uint8) for c in spec.cameras}

    server = PolicyServer(loaded.policy, run_id=RUN, version=0)
    f = some_frames()
    first = reply_of(server.handle(request(f))).action
    for _ in range(6):
        again = reply_of(server.handle(request(f))).action
        np.testing.assert_array_equal(again, first)
        server.handle(request(some_frames()))  # other requests in between change nothing
    other = PolicyServer(fresh_policy(cfg).policy, run_id=RUN, version=0)
    np.testing.assert_array_equal(reply_of(other.handle(request(f))).action, first)


def fresh(run_folder: Path) -> LoadedPolicy:
    """A policy loaded from the checkpoint (its act generator at its seeded start)."""
    return load_policy(run_folder)


def test_handle_gives_the_local_action_for_any_subset(run_folder: Path) -> None:
    served, local = fresh(run_folder), fresh(run_folder)
    server = PolicyServer(served.policy, run_id=RUN, version=served.version)
    for seed, cams in enumerate([("cam_a", "cam_b"), ("cam_b",), ("cam_a",), ("cam_a", "cam_b")]):
        f = frames(seed, cams)
        r = reply_of(server.handle(request(f)))
        assert r.error == "" and r.policy_version == VERSION and r.cameras_used == cams
        want = act_as_served(local, f, cams)
        np.testing.assert_array_equal(r.action, want)
    assert server.counters.replies == 4 and server.counters.error_count == 0


def raw_frame(dtype: str, shape: list[int]) -> dict[str, Any]:
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return {"dtype": dtype, "shape": shape, "codec": "none", "data": bytes(n)}


ONE = frames(1, ("cam_a",))
A_REPLY = ActReply(run_id=RUN, sender="x", seq=0, action=np.zeros(2, np.float32), policy_version=1)
BAD_REQUESTS = [
    (b"", "malformed", "header"),
    (b"garbage bytes", "malformed", "header"),
    (os.urandom(300), "malformed", ""),
    (request(ONE, run="other"), "foreign_run", "other"),
    (request({"cam_z": ONE["cam_a"]}), "unknown_camera", "cam_z"),
    (request({"cam_a": np.zeros((3, 8, 16), np.uint8)}), "bad_shape", "(3, 16, 16)"),
    (request({"cam_a": np.zeros((6, 16, 16), np.uint8)}), "bad_shape", "frame_stack"),
    (request(ONE, proprio=np.zeros(2, np.float32)), "bad_proprio", "no proprio"),
    (raw_request({"cam_a": raw_frame("float32", [3, 16, 16])}), "malformed", "uint8"),
    (
        raw_request({"cam_a": {**raw_frame("uint8", [0]), "shape": [3, 2048, 2048]}}),
        "oversized",
        "",
    ),
    (raw_request({"cam_a": raw_frame("int16", [3, 8, 8])}), "malformed", "uint8"),
    (raw_request({}), "malformed", "cameras"),
    (encode(A_REPLY), "wrong_type", "ActReply"),
]


@pytest.mark.parametrize(("payload", "reason", "text"), BAD_REQUESTS)
def test_bad_requests_get_an_error_reply_and_the_server_goes_on(
    run_folder: Path, payload: bytes, reason: str, text: str
) -> None:
    loaded = fresh(run_folder)
    server = PolicyServer(loaded.policy, run_id=RUN, version=loaded.version)
    r = reply_of(server.handle(payload))
    assert r.error and text in r.error and r.action.shape == (0,) and r.cameras_used == ()
    assert server.counters.errors == {reason: 1}
    good = reply_of(server.handle(request(frames(2))))
    assert good.error == "" and good.action.shape == (2,)
    assert server.counters.requests == 2 and server.counters.replies == 1


def test_missing_proprio_is_an_error_when_the_policy_uses_it(tmp_path: Path) -> None:
    cfg = smoke_cfg(tmp_path, env={"proprio": True})
    loaded = policy_from_state(checkpoint_state(cfg))
    server = PolicyServer(loaded.policy, run_id=RUN, version=loaded.version)
    r = reply_of(server.handle(request(frames(0))))
    assert "missing proprio" in r.error
    r = reply_of(server.handle(request(frames(0), proprio=np.zeros(3, np.float32))))
    assert "(2,)" in r.error
    r = reply_of(server.handle(request(frames(0), proprio=np.zeros(2, np.float32))))
    assert r.error == "" and r.action.shape == (2,)
    assert server.counters.errors == {"bad_proprio": 2}


def test_client_over_an_in_process_transport(run_folder: Path) -> None:
    served, local = fresh(run_folder), fresh(run_folder)
    server = PolicyServer(served.policy, run_id=RUN, version=served.version)
    bus = InProcessTransport()
    with PolicyClient(InProcessTransport(bus.bus), RUN) as client:
        with pytest.raises(PolicyTimeoutError, match="no policy server"):
            client.act(frames(0), timeout=0.1)
        bus.declare_queryable(keys.policy_act_key(RUN), server.handle)
        bus.declare_token(keys.alive_key(RUN, "policy_server", "p"))
        assert client.wait_for_server(1.0)
        f = frames(0, ("cam_b",))
        r = client.act(f)
        np.testing.assert_array_equal(r.action, act_as_served(local, f))
        with pytest.raises(PolicyReplyError, match="cam_z") as e:
            client.act({"cam_z": f["cam_b"]})
        assert e.value.reply.policy_version == VERSION
        with pytest.raises(ValueError, match="uint8"):
            client.act({"cam_a": f["cam_b"].astype(np.float32)})
    bus.close()


# ---- `mvd-cluster serve` in its own process, real Zenoh --------------------------------------


@pytest.mark.timeout(120)
def test_serve_answers_another_process_over_zenoh(run_folder: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [str(EXE), "serve", str(run_folder), "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "MVD_LOG_LEVEL": "INFO"},
    )
    local = fresh(run_folder)  # the same checkpoint and seed as the server's copy
    try:
        settings = ZenohSettings(mode="client", connect=(endpoint,), close_timeout_s=5.0)
        deadline = time.monotonic() + 60
        client = None
        while client is None:  # the server's session opens after its imports
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            try:
                client = PolicyClient(settings, RUN)
            except RuntimeError:
                assert time.monotonic() < deadline, "the server never listened"
                time.sleep(0.2)
        with client:
            assert client.wait_for_server(30.0)
            both = frames(10)
            r = client.act(both, timeout=10.0)
            assert r.cameras_used == ("cam_a", "cam_b") and r.policy_version == VERSION
            same(r.action, act_as_served(local, both))
            one = frames(11, ("cam_b",))
            r = client.act(one, timeout=10.0)
            assert r.cameras_used == ("cam_b",)
            same(r.action, act_as_served(local, one))
            # bad requests: an error reply each, and the server keeps serving
            with pytest.raises(PolicyReplyError, match="cam_z"):
                client.act({"cam_z": one["cam_b"]}, timeout=10.0)
            with pytest.raises(PolicyReplyError, match="shape"):
                client.act({"cam_a": np.zeros((3, 4, 4), np.uint8)}, timeout=10.0)
            raw = client.transport.get(keys.policy_act_key(RUN), b"\x00garbage", timeout=10.0)
            assert raw is not None and "header" in reply_of(raw).error
            r = client.act(both, timeout=10.0)
            same(r.action, act_as_served(local, both))
        example = subprocess.run(
            [
                sys.executable,
                str(REPO / "examples" / "robot_client.py"),
                "--connect",
                endpoint,
                "--run",
                RUN,
                "--cameras",
                "cam_a",
                "--size",
                "16",
                "--steps",
                "2",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert example.returncode == 0, example.stdout + example.stderr
        assert "step 1: action" in example.stdout and "cameras cam_a" in example.stdout
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, out
    assert "8 requests, 5 actions" in out and "unknown_camera 1" in out, out


def test_serve_rejects_bad_arguments_in_one_line(tmp_path: Path) -> None:
    for args, what in [
        ([str(tmp_path)], "CHECKPOINT"),
        ([str(tmp_path / "nope")], "CHECKPOINT"),
        ([str(tmp_path), "--listen", "7448"], "--listen"),
        ([str(tmp_path), "--mode", "client"], "--mode"),
    ]:
        out = cli_here("serve", *args)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and what in lines[0], out.stderr


def test_serve_refuses_an_open_address_without_insecure() -> None:
    """The policy server has no access control: every interface only when asked."""
    from deploy.commands.policies import loopback_only

    assert loopback_only("tcp/127.0.0.1:7448") and loopback_only("tcp/[::1]:7448")
    assert loopback_only("tcp/localhost:7448") and loopback_only("tcp/127.0.0.2:7448")
    assert not loopback_only("tcp/0.0.0.0:7448") and not loopback_only("tcp/10.0.0.1:7448")
    assert not loopback_only("tcp/robot-host:7448")
    out = cli_here("serve", "runs/none", "--listen", "tcp/0.0.0.0:7448")
    assert out.returncode == 2 and "without --insecure" in out.stderr, out.stderr
    out = cli_here("serve", "runs/none", "--listen", "tcp/0.0.0.0:7448", "--insecure")
    assert out.returncode == 2 and "no such file or folder" in out.stderr  # past that check
