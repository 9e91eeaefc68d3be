"""Per-role access control (protocol/access.py) with real Zenoh sessions on 127.0.0.1.

The learner's router session opened by `open_transport` with an access folder; clients of each
role with their credentials. The policy is generated from `keys.wiring()`; these tests check
the denials that matter (issue 17): an actor cannot publish weights, progress, another actor's
chunks or the learner's liveliness token; a session without (the right) password cannot join;
what wiring() gives each role still flows.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from protocol_helpers import free_port, wait_until

from mvd.config import NetworkConfig
from protocol import ZenohSettings, ZenohTransport, keys
from protocol.access import (
    DICTIONARY_FILE,
    MANIFEST_FILE,
    AccessFolder,
    Principal,
    access_control,
    grants,
    run_principals,
    write_credentials,
)
from protocol.session import ACCESS_ENV, SessionConfigError, access_overrides, open_transport

pytestmark = pytest.mark.timeout(60)
RUN = "acl-run"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return write_credentials(tmp_path / "access", RUN, run_principals(2))


@pytest.fixture
def cluster(folder: Path) -> Iterator[tuple[NetworkConfig, ZenohTransport]]:
    """The learner's router session under access control; closed (bounded) after the test."""
    net = NetworkConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    learner = open_transport(net, "learner", access=folder)
    opened: list[ZenohTransport] = [learner]
    yield net, learner
    for t in opened:
        t.close()


def _client(net: NetworkConfig, folder: Path, role: str, pid: str | None = None) -> ZenohTransport:
    return open_transport(net, role, access=folder, process_id=pid, wait_s=5.0)  # type: ignore[arg-type]


def _quiet(sub: object, seconds: float = 0.4) -> list[bytes]:
    time.sleep(seconds)
    return [s.payload for s in sub.drain()]  # type: ignore[attr-defined]


def test_actor_cannot_publish_weights_progress_or_pose_as_another(
    cluster: tuple[NetworkConfig, ZenohTransport], folder: Path
) -> None:
    net, learner = cluster
    chunks = learner.subscribe(keys.transitions_all_key(RUN))
    evals = learner.subscribe(keys.eval_all_key(RUN))
    actor = _client(net, folder, "actor", "actor0")
    evaluator = _client(net, folder, "evaluator")
    try:
        weights_at_eval = evaluator.subscribe(keys.weights_key(RUN))
        progress_at_eval = evaluator.subscribe(keys.progress_key(RUN))
        assert actor.wait_for_subscribers(keys.transitions_key(RUN, "actor0"), 5.0)
        actor.publish(keys.transitions_key(RUN, "actor0"), b"own chunk")
        actor.publish(keys.transitions_key(RUN, "actor1"), b"posing as actor1")
        actor.publish(keys.weights_key(RUN), b"fake weights")
        actor.publish(keys.progress_key(RUN), b"fake done")
        actor.publish(keys.eval_key(RUN, "all"), b"fake eval")
        assert wait_until(lambda: len(chunks) >= 1, 5.0)
        # The learner's own puts reach the evaluator (wiring: weights, progress -> evaluator).
        assert wait_until(lambda: learner.wait_for_subscribers(keys.weights_key(RUN), 0.1), 5.0)
        learner.publish(keys.weights_key(RUN), b"real weights")
        learner.publish(keys.progress_key(RUN), b"real progress")
        assert wait_until(lambda: len(weights_at_eval) >= 1 and len(progress_at_eval) >= 1, 5)
        evaluator.publish(keys.eval_key(RUN, "all"), b"real eval")
        assert wait_until(lambda: len(evals) >= 1, 5.0)

        assert [(s.key, s.payload) for s in chunks.drain()] == [
            (keys.transitions_key(RUN, "actor0"), b"own chunk")
        ]
        assert _quiet(weights_at_eval) == [b"real weights"]
        assert _quiet(progress_at_eval) == [b"real progress"]
        assert _quiet(evals) == [b"real eval"]
        assert _quiet(chunks) == []
    finally:
        actor.close()
        evaluator.close()


def test_liveliness_only_under_own_role_and_id(
    cluster: tuple[NetworkConfig, ZenohTransport], folder: Path
) -> None:
    net, _ = cluster
    actor = _client(net, folder, "actor", "actor0")
    supervisor = _client(net, folder, "supervisor")
    try:
        seen: list[str] = []
        supervisor.watch_liveliness(keys.alive_all_key(RUN), lambda k, alive: seen.append(k))
        actor.declare_token(keys.alive_key(RUN, "learner", "learner"))
        actor.declare_token(keys.alive_key(RUN, "actor", "actor1"))
        actor.declare_token(keys.alive_key(RUN, "actor", "actor0"))
        assert wait_until(lambda: keys.alive_key(RUN, "actor", "actor0") in seen, 5.0)
        time.sleep(0.3)
        assert seen == [keys.alive_key(RUN, "actor", "actor0")]
    finally:
        actor.close()
        supervisor.close()


def test_latest_weights_query_works_for_an_actor(
    cluster: tuple[NetworkConfig, ZenohTransport], folder: Path
) -> None:
    net, learner = cluster
    learner.declare_queryable(keys.latest_weights_key(RUN), lambda _req: b"newest")
    actor = _client(net, folder, "actor", "actor1")
    status = _client(net, folder, "status")
    try:
        assert actor.get(keys.latest_weights_key(RUN), timeout=3.0) == b"newest"
        # status is no weights subscriber in wiring(): the query is denied, nothing answers
        assert status.get(keys.latest_weights_key(RUN), timeout=1.0) is None
    finally:
        actor.close()
        status.close()


def test_unauthenticated_and_wrong_password_clients_cannot_join(
    cluster: tuple[NetworkConfig, ZenohTransport], folder: Path, tmp_path: Path
) -> None:
    net, _ = cluster
    with pytest.raises(RuntimeError, match="cannot open"):
        open_transport(net, "status", wait_s=0.0)
    other = write_credentials(tmp_path / "other", RUN, run_principals(1))  # other passwords
    with pytest.raises(RuntimeError, match="cannot open"):
        open_transport(net, "status", access=other, wait_s=0.0)


def test_no_access_folder_is_todays_behaviour(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ACCESS_ENV, raising=False)
    assert access_overrides("learner", "router") == ()
    assert access_overrides("actor", "client", process_id="actor0") == ()


def test_env_variable_switches_it_on(monkeypatch: pytest.MonkeyPatch, folder: Path) -> None:
    monkeypatch.setenv(ACCESS_ENV, str(folder))
    client = dict(access_overrides("actor", "client", process_id="actor0"))
    assert json.loads(client["transport/auth/usrpwd/user"]) == "actor-actor0"
    router = dict(access_overrides("learner", "router"))
    assert json.loads(router["access_control"])["default_permission"] == "deny"


def test_unknown_principal_or_folder_is_a_config_error(tmp_path: Path, folder: Path) -> None:
    net = NetworkConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(SessionConfigError, match="no credentials for 'actor-actor7'"):
        open_transport(net, "actor", access=folder, process_id="actor7", wait_s=0.0)
    with pytest.raises(SessionConfigError, match="unusable"):
        open_transport(net, "status", access=tmp_path / "nowhere", wait_s=0.0)


def test_credentials_are_private_and_kept(tmp_path: Path) -> None:
    folder = write_credentials(tmp_path / "a", RUN, run_principals(1))
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700
    for name in (DICTIONARY_FILE, MANIFEST_FILE):
        assert stat.S_IMODE(os.stat(folder / name).st_mode) == 0o600
    before = AccessFolder.load(folder).passwords
    write_credentials(folder, RUN, run_principals(3))  # a resume with more actors
    after = AccessFolder.load(folder).passwords
    assert {u: after[u] for u in before} == before
    assert "actor-actor2" in after
    lines = (folder / DICTIONARY_FILE).read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == sorted(after)
    write_credentials(folder, "another-run", run_principals(1))  # never reuse across runs
    assert AccessFolder.load(folder).passwords["learner"] != before["learner"]


def test_policy_is_the_wiring_table() -> None:
    def puts(p: Principal) -> set[str]:
        return {k for flow, m, k in grants(RUN, p) if flow == "ingress" and m == "put"}

    assert puts(Principal("actor", "actor3")) == {
        keys.transitions_key(RUN, "actor3"),
        keys.heartbeat_key(RUN, "actor", "actor3"),
    }
    assert puts(Principal("learner")) == {
        keys.weights_key(RUN),
        keys.progress_key(RUN),
        f"mvd/{RUN}/heartbeat/learner/*",
    }
    assert puts(Principal("evaluator")) == {
        keys.eval_all_key(RUN),
        f"mvd/{RUN}/heartbeat/evaluator/*",
    }
    assert puts(Principal("status")) == set()
    acl = access_control(RUN, run_principals(2))
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {p.user for p in run_principals(2)}
    for wire in keys.wiring(RUN):  # every publisher of every wire is granted something on it
        for role in wire.publishers:
            p = Principal(role, "actor0" if role == "actor" else None)
            assert any(k.split("/")[2] == wire.key.split("/")[2] for _, _, k in grants(RUN, p))
    by_cert = access_control(RUN, run_principals(1), match="cert_common_names")
    assert by_cert["subjects"][0] == {"id": "actor-actor0", "cert_common_names": ["actor-actor0"]}
    with pytest.raises(ValueError, match="process id"):
        Principal("actor")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl for the certificates")
def test_mutual_tls_with_a_certificate_per_role_applies_the_same_rules(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    subprocess.run(
        [
            "bash",
            str(REPO / "deploy/zenoh/make_certs.sh"),
            "--out",
            str(certs),
            "--clients",
            "actor-actor0",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )

    def tls(**files: str) -> tuple[tuple[str, str], ...]:
        conf: dict[str, object] = {k: str(certs / v) for k, v in files.items()}
        conf |= {
            "root_ca_certificate": str(certs / "ca.pem"),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        return (("transport/link/tls", json.dumps(conf)),)

    ep = f"tls/localhost:{free_port()}"
    acl = access_control(RUN, run_principals(1), match="cert_common_names")
    router = ZenohTransport(
        ZenohSettings(
            mode="router",
            listen=(ep,),
            overrides=(
                *tls(listen_private_key="router.key", listen_certificate="router.pem"),
                ("access_control", json.dumps(acl)),
            ),
        )
    )
    try:
        chunks = router.subscribe(keys.transitions_all_key(RUN))
        progress = router.subscribe(keys.progress_key(RUN))
        actor = ZenohTransport(
            ZenohSettings(
                mode="client",
                connect=(ep,),
                overrides=tls(
                    connect_private_key="actor-actor0.key", connect_certificate="actor-actor0.pem"
                ),
            )
        )
        try:
            assert actor.wait_for_subscribers(keys.transitions_key(RUN, "actor0"), 5.0)
            actor.publish(keys.progress_key(RUN), b"fake done")
            actor.publish(keys.transitions_key(RUN, "actor0"), b"own chunk")
            assert wait_until(lambda: len(chunks) >= 1, 5.0)
            assert _quiet(progress) == []
        finally:
            actor.close()
    finally:
        router.close()
