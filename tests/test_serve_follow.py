"""`serve --follow`: a policy server kept on a live run's newest weights.

`PolicyServer.load_weights` and `WeightsFollower` without a network (in-process transport), and
`mvd-cluster serve --follow` in its own process following a real `mvd-cluster up` smoke cluster
over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cluster_helpers import cli_here

from actors.policy_server import PolicyServer, WeightsFollower, fresh_policy
from mvd import export
from mvd.agents import Policy
from mvd.config import RunConfig, preset
from protocol import ActReply, ActRequest, InProcessTransport, ZenohSettings, decode, encode, keys
from protocol.messages import Weights
from protocol.policy_client import PolicyClient

EXE = Path(sys.executable).with_name("mvd-cluster")
RUN = "follow"
ONE = ("cam_a",)  # one camera: z = (s_a, p_a), no camera draw, so actions compare exactly


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cfg_of(tmp_path: Path) -> RunConfig:
    return preset("smoke", run_id=RUN, runs_dir=str(tmp_path))


def other_policy(cfg: RunConfig, seed: int) -> Policy:
    """The run's networks with other weights (another init seed): what a later broadcast holds."""
    return Policy(cfg.agent, fresh_policy(cfg).policy.spec, seed=seed)


def weights(policy: Policy, version: int, **tensors: np.ndarray) -> Weights:
    arrays = {k: v.numpy().copy() for k, v in policy.tensors().items()}
    return Weights(
        run_id=RUN,
        sender="learner",
        seq=version,
        policy_version=version,
        tensors={**arrays, **tensors},
    )


def frame(seed: int) -> dict[str, np.ndarray]:
    return {"cam_a": np.random.default_rng(seed).integers(0, 256, (3, 16, 16), dtype=np.uint8)}


def ask(server: PolicyServer, f: dict[str, np.ndarray]) -> ActReply:
    r = decode(
        server.handle(encode(ActRequest(run_id=RUN, sender="r", seq=0, frames=f))),
        expected_run=RUN,
        expect=ActReply,
    )
    assert isinstance(r, ActReply) and not r.error, r
    return r


def local_action(policy: Policy, f: dict[str, np.ndarray]) -> np.ndarray:
    return policy.act(f, cameras=ONE, deterministic=True)


# ---- load_weights: no network ----------------------------------------------------------------


def test_loaded_weights_answer_the_next_request_with_their_version(tmp_path: Path) -> None:
    cfg = cfg_of(tmp_path)
    start = fresh_policy(cfg)
    server = PolicyServer(start.policy, run_id=RUN, version=0)
    f = frame(0)
    assert ask(server, f).policy_version == 0
    for version, seed in ((1, 11), (2, 12), (1, 13)):  # a restarted learner may go back
        newer = other_policy(cfg, seed)
        server.load_weights(weights(newer, version).tensors, version)
        r = ask(server, f)
        assert r.policy_version == version
        np.testing.assert_array_equal(r.action, local_action(newer, f))
    assert server.counters.weights_loaded == 3


def test_a_request_in_progress_keeps_its_weights_the_swap_waits(tmp_path: Path) -> None:
    cfg = cfg_of(tmp_path)
    old, new = other_policy(cfg, 1), other_policy(cfg, 2)
    f = frame(1)
    want_old, want_new = local_action(old, f), local_action(new, f)
    server = PolicyServer(other_policy(cfg, 1), run_id=RUN, version=1)
    inside, release = threading.Event(), threading.Event()
    act = server.policy.act

    def slow_act(*args: Any, **kwargs: Any) -> np.ndarray:  # a request that takes a while
        inside.set()
        assert release.wait(10)
        return act(*args, **kwargs)

    server.policy.act = slow_act  # type: ignore[method-assign]
    replies: list[ActReply] = []
    request = threading.Thread(target=lambda: replies.append(ask(server, f)))
    request.start()
    assert inside.wait(10)
    load = threading.Thread(target=server.load_weights, args=(weights(new, 2).tensors, 2))
    load.start()
    load.join(1.0)
    assert load.is_alive() and server.version == 1  # loaded into the spare, waiting to swap
    release.set()
    request.join(10)
    load.join(10)
    assert not load.is_alive()
    (r,) = replies
    assert r.policy_version == 1
    np.testing.assert_array_equal(r.action, want_old)  # all old weights, none of the new
    r = ask(server, f)
    assert r.policy_version == 2
    np.testing.assert_array_equal(r.action, want_new)


# ---- WeightsFollower over an in-process transport --------------------------------------------


def test_follower_takes_the_latest_then_the_newest_broadcast(tmp_path: Path) -> None:
    cfg = cfg_of(tmp_path)
    server = PolicyServer(fresh_policy(cfg).policy, run_id=RUN, version=0)
    bus = InProcessTransport()
    v2 = other_policy(cfg, 2)
    bus.serve_latest(keys.latest_weights_key(RUN), lambda: encode(weights(v2, 2)))
    follower = WeightsFollower(server, InProcessTransport(bus.bus), cfg, fetch_timeout_s=1.0)
    f = frame(2)
    assert follower.poll() and ask(server, f).policy_version == 2  # a late joiner acts at once
    v3, v4 = other_policy(cfg, 3), other_policy(cfg, 4)
    bus.publish(keys.weights_key(RUN), encode(weights(v3, 3)))
    bus.publish(keys.weights_key(RUN), encode(weights(v4, 4)))
    assert follower.poll()
    r = ask(server, f)
    assert r.policy_version == 4  # only the newest of what arrived is loaded
    np.testing.assert_array_equal(r.action, local_action(v4, f))
    assert not follower.poll() and server.counters.weights_loaded == 2
    follower.close()
    bus.close()


def test_weights_that_do_not_fit_are_counted_and_dropped(tmp_path: Path) -> None:
    cfg = cfg_of(tmp_path)
    start = other_policy(cfg, 1)
    server = PolicyServer(other_policy(cfg, 1), run_id=RUN, version=1)
    bus = InProcessTransport()
    follower = WeightsFollower(server, InProcessTransport(bus.bus), cfg, fetch_timeout_s=0.1)
    follower.broadcast_seen = True  # no latest-weights fetch in this test
    f = frame(3)
    good = weights(other_policy(cfg, 5), 5)
    name = next(iter(good.tensors))
    bad = [
        weights(start, 2, **{"encoders.unknown": np.zeros(3, np.float32)}),
        weights(start, 3, **{name: np.zeros((2, 2), np.float32)}),
    ]
    for w in bad:
        bus.publish(keys.weights_key(RUN), encode(w))
        assert not follower.poll()
    bus.publish(keys.weights_key(RUN), b"\x00not weights")
    assert not follower.poll()
    other_run = Weights(
        run_id="other", sender="learner", seq=1, policy_version=9, tensors=good.tensors
    )
    bus.publish(keys.weights_key(RUN), encode(other_run))
    assert not follower.poll()
    rogue = Weights(run_id=RUN, sender="actor0", seq=1, policy_version=99, tensors=good.tensors)
    bus.publish(keys.weights_key(RUN), encode(rogue))  # fits, but not from the learner
    assert not follower.poll()
    assert follower.counters.dropped["bad_tensors"] == 2
    assert follower.counters.dropped["not_from_learner"] == 1
    assert follower.counters.total_dropped == 5 and server.counters.weights_dropped == 5
    r = ask(server, f)  # still serving, with the weights it had
    assert r.policy_version == 1
    np.testing.assert_array_equal(r.action, local_action(start, f))
    bus.publish(keys.weights_key(RUN), encode(good))
    assert follower.poll() and ask(server, f).policy_version == 5
    follower.close()
    bus.close()


# ---- `mvd-cluster serve --follow` beside `mvd-cluster up`, real Zenoh ------------------------


def stop_process(proc: subprocess.Popen[str], timeout: float) -> str:
    """SIGINT, then SIGKILL of its process group after `timeout`; its output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=10)
    return out or ""


@pytest.mark.timeout(300)
def test_serve_follows_a_live_smoke_cluster(tmp_path: Path) -> None:
    """Two servers follow one run: one joined by the run folder here, one as from another host
    (`--connect` to the learner and no run folder: the config comes from the learner's
    queryable). Each answers with the run's newest weights while it trains."""
    learner_ep = f"tcp/127.0.0.1:{free_port()}"
    popen: dict[str, Any] = dict(
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    up = subprocess.Popen(
        [
            str(EXE),
            "up",
            "--preset",
            "smoke",
            "--actors",
            "1",
            "--evaluators",
            "none",
            "--steps",
            "3000",
            "--run",
            RUN,
            "--runs-dir",
            str(tmp_path),
            "--listen",
            learner_ep,
            "--no-live",
        ],
        **popen,
    )
    joins = ("folder", "another_host")
    servers: dict[str, subprocess.Popen[str]] = {}
    versions: dict[str, list[int]] = {j: [] for j in joins}
    outs: dict[str, str] = {}
    try:
        deadline = time.monotonic() + 120
        access = tmp_path / RUN / "access"  # the run's credentials (access control: the default)
        while not (access / "access.json").is_file():
            assert up.poll() is None and time.monotonic() < deadline, "up wrote no credentials"
            time.sleep(0.2)
        where = {
            "folder": (["--runs-dir", str(tmp_path)], {}),
            "another_host": (
                ["--runs-dir", str(tmp_path / "elsewhere"), "--connect", learner_ep],
                {"MVD_ACCESS_DIR": str(access)},
            ),
        }
        serve_eps = {j: f"tcp/127.0.0.1:{free_port()}" for j in joins}
        for j in joins:
            args, creds = where[j]
            servers[j] = subprocess.Popen(
                [str(EXE), "serve", "--follow", RUN, *args, "--listen", serve_eps[j]],
                **popen,
                env={**os.environ, "MVD_LOG_LEVEL": "INFO", **creds},
            )
        clients: dict[str, PolicyClient] = {}
        for j in joins:
            settings = ZenohSettings(mode="client", connect=(serve_eps[j],), close_timeout_s=5.0)
            while j not in clients:  # the server's session opens after its imports
                assert servers[j].poll() is None and time.monotonic() < deadline, (
                    f"serve ({j}) never listened"
                )
                try:
                    clients[j] = PolicyClient(settings, RUN)
                except RuntimeError:
                    time.sleep(0.5)
        try:
            for c in clients.values():
                assert c.wait_for_server(60.0)
            f = frame(4)
            deadline = time.monotonic() + 150
            # replies' versions while the run trains: increasing, four distinct ones at least
            while (
                any(len(set(v)) < 4 for v in versions.values())
                and time.monotonic() < deadline
                and up.poll() is None
            ):
                for j, c in clients.items():
                    r = c.act(f, timeout=10.0)
                    assert r.cameras_used == ONE and r.action.shape == (2,)
                    versions[j].append(r.policy_version)
                time.sleep(0.2)
        finally:
            for c in clients.values():
                c.close()
    finally:
        outs = {j: stop_process(s, 30) for j, s in servers.items()}
        up_out = stop_process(up, 240)
    for j in joins:
        v, out = versions[j], outs[j]
        assert len(set(v)) >= 4, (j, v, out, up_out[-3000:])
        assert v == sorted(v) and v[-1] > 1, (j, v)
        assert servers[j].returncode == 0, out
        # nothing dropped: a follower that lags behind on a loaded machine skips the oldest of
        # its queued broadcasts (superseded, not dropped), and none is bad or foreign
        found = re.search(
            rf"following {RUN}: \d+ weight sets loaded, (\d+) dropped, \d+ superseded", out
        )
        assert found, (j, out)
        assert int(found.group(1)) == 0, (j, out)
        assert not re.search(r"dropped \d+ message\(s\)", out), (j, out)  # no drop logged


def test_serve_follow_rejects_bad_arguments_in_one_line(tmp_path: Path) -> None:
    other = preset("smoke", run_id="wide", runs_dir=str(tmp_path), env={"image_size": 32})
    (tmp_path / "wide").mkdir()
    (tmp_path / "wide" / "config.json").write_text(json.dumps(other.to_dict()))
    exported = tmp_path / "exported"
    cfg = cfg_of(tmp_path)
    export.save(fresh_policy(cfg).policy, exported, cfg)  # 16x16 networks: not the 32x32 run's
    for args, what in [
        ([], "CHECKPOINT is missing"),
        (["--follow", "nope", "--runs-dir", str(tmp_path)], "--follow"),
        ([str(exported), "--follow", str(tmp_path / "wide")], "tensors differ"),
    ]:
        out = cli_here("serve", *args)  # each refused before anything starts
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and what in lines[0], out.stderr
