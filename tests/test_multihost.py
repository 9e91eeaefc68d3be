"""Multi-host deployment (issue 8): the router command, the Zenoh json5 configs under
deploy/zenoh/, access control (mutual TLS, passwords), loopback-only defaults, and a cluster
split over two "hosts" (network namespaces with a veth pair between them).

The namespace tests need root and a working `ip netns`; they skip with the reason otherwise.
Every process a test starts is stopped by pid and every namespace deleted afterwards.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cluster_helpers import EXE, QUICK, cli_here, free_port, rows, wait_for
from netns_helpers import A_IP, B_IP, PY, Hosts, Procs

from deploy.router import DEFAULT_LISTEN, router_settings
from mvd.config import NetworkConfig
from protocol import keys
from protocol.session import SessionConfigError, SessionStoppedError, open_transport
from protocol.transport import Subscription
from protocol.zenoh_transport import ZenohSettings, ZenohTransport, zenoh_config

REPO = Path(__file__).resolve().parents[1]
ZDIR = REPO / "deploy" / "zenoh"
MAKE_CERTS = ZDIR / "make_certs.sh"


# -- helpers ----------------------------------------------------------------------------------


def make_certs(out: Path, *sans: str) -> dict[str, str]:
    """Run deploy/zenoh/make_certs.sh into `out`; returns the credentials it wrote."""
    r = subprocess.run(
        ["bash", str(MAKE_CERTS), "--out", str(out), *sans],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    creds = (out / "credentials.txt").read_text().split()
    return dict(line.split(":", 1) for line in creds)


def variant(src: str, dest: Path, **replace: str) -> Path:
    """A copy of the shipped deploy/zenoh/`src` with text replaced (a password, a cert path)."""
    text = (ZDIR / src).read_text()
    for old, new in replace.items():
        assert old in text, f"{old!r} not in {src}"
        text = text.replace(old, new)
    dest.write_text(text)
    return dest


def start_router(
    procs: Procs, cwd: Path, *args: str, prefix: tuple[str, ...] = ()
) -> subprocess.Popen[bytes]:
    p = procs.start("router", [*prefix, str(EXE), "router", "--interval", "1", *args], cwd=cwd)
    wait_for(lambda: "listening on" in procs.output(p) or p.poll() is not None, 30, "the router")
    assert p.poll() is None, procs.output(p)
    return p


def client(endpoint: str, config: Path | None = None) -> ZenohTransport:
    """A client session as mvd-cluster opens one (scouting forced off)."""
    return ZenohTransport(
        ZenohSettings(
            mode="client",
            connect=(endpoint,),
            config_file=str(config) if config else None,
            close_timeout_s=3.0,
        )
    )


def rogue_peer(endpoint: str, config: Path | None) -> zenoh.Session:
    """A peer with `config`'s credentials: unlike a client it opens even if its only link
    is refused. No listener of its own (a tls-only config has no tcp for Zenoh's default)."""
    c = zenoh.Config.from_file(str(config)) if config else zenoh.Config()
    for key, value in (
        ("mode", "peer"),
        ("listen/endpoints", []),
        ("connect/endpoints", [endpoint]),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
    ):
        c.insert_json5(key, json.dumps(value))
    return zenoh.open(c)


def drain(sub: Subscription, wait_s: float, until: int | None = None) -> list[bytes]:
    """What arrives in `wait_s` (or until `until` payloads have)."""
    deadline, got = time.monotonic() + wait_s, list[bytes]()
    while time.monotonic() < deadline and (until is None or len(got) < until):
        s = sub.get(timeout=0.05)
        if s is not None:
            got.append(s.payload)
    return got


RUN = "mh"
WEIGHTS, TRANSITIONS = keys.weights_key(RUN), keys.transitions_key(RUN, "actor0")


def assert_guarded(endpoint: str, good: Path, bad: list[tuple[str, Path | None]]) -> None:
    """A client with the `good` config can publish weights and transitions to another good
    client through the router; each `bad` one cannot open a client session, and as a peer
    (which opens without a link) has no link and delivers nothing."""
    with client(endpoint, good) as learner_side, client(endpoint, good) as actor_side:
        weights = learner_side.subscribe(keys.weights_key(RUN))
        transitions = learner_side.subscribe(keys.transitions_all_key(RUN))
        assert actor_side.wait_for_subscribers(TRANSITIONS, 10)
        rogues = []
        try:
            for name, cfg in bad:
                with pytest.raises(RuntimeError, match="Unable to connect"):
                    client(endpoint, cfg)
                rogues.append(rogue := rogue_peer(endpoint, cfg))
                assert list(rogue.info.transports()) == [], name  # no link to anyone
                rogue.put(WEIGHTS, b"rogue weights " + name.encode())
                rogue.put(TRANSITIONS, b"rogue chunk " + name.encode())
            # none of them delivered (one wait for all: each would come before "chunk" below)
            assert drain(weights, 0.5) == [] and drain(transitions, 0.5) == []
        finally:
            for rogue in rogues:
                rogue.close()
        actor_side.publish(TRANSITIONS, b"chunk")
        actor_side.publish(WEIGHTS, b"weights")
        assert drain(transitions, 2.0, until=1) == [b"chunk"]  # no rogue payload came first
        assert drain(weights, 1.0, until=1) == [b"weights"]


# -- the configs ------------------------------------------------------------------------------


def json5_files() -> list[Path]:
    return sorted(ZDIR.glob("*.json5"))


def test_the_shipped_configs_exist() -> None:
    names = {p.name for p in json5_files()}
    assert {
        "peer.json5",
        "client.json5",
        "router.json5",
        "router-tls.json5",
        "client-tls.json5",
        "router-auth.json5",
        "client-auth.json5",
        "router-tls-auth.json5",
        "client-tls-auth.json5",
    } <= names


@pytest.mark.timeout(30)
@pytest.mark.parametrize("path", json5_files(), ids=lambda p: p.name)
def test_every_zenoh_config_loads_and_keeps_scouting_off(path: Path) -> None:
    config = zenoh.Config.from_file(str(path))  # Zenoh rejects an unknown or misspelt key
    # null would mean "not in the file" (Zenoh's default, multicast on): it must say false
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("scouting/gossip/enabled") == "false"
    mode = json.loads(config.get_json("mode"))
    assert mode in ("peer", "client", "router")
    listen = json.loads(config.get_json("listen/endpoints"))
    listen = listen.get(mode, []) if isinstance(listen, dict) else listen
    if mode == "client":
        assert listen == []
    wide = [e for e in listen if "0.0.0.0" in e or "[::]" in e]
    if wide:  # only where joining needs credentials
        mtls = config.get_json("transport/link/tls/enable_mtls") == "true"
        tls_only = json.loads(config.get_json("transport/link/protocols")) == ["tls"]
        auth = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
        assert (mtls and tls_only) or auth, f"{path.name} listens on {wide} without credentials"
    # and mvd-cluster's own config builder keeps it off whatever the file says
    forced = zenoh_config(
        ZenohSettings(mode=mode, config_file=str(path), connect=("tcp/127.0.0.1:1",))
    )
    assert forced.get_json("scouting/multicast/enabled") == "false"


def test_default_endpoints_are_loopback_only() -> None:
    net = NetworkConfig()
    assert net.listen == ("tcp/127.0.0.1:7447",) and net.learner_mode == "router"
    assert DEFAULT_LISTEN == ("tcp/127.0.0.1:7447",)
    assert router_settings().listen == DEFAULT_LISTEN
    assert router_settings(config_file=ZDIR / "router.json5").listen == ()  # the file's
    assert json.loads(
        zenoh.Config.from_file(str(ZDIR / "router.json5")).get_json("listen/endpoints")
    ) == ["tcp/127.0.0.1:7447"]
    assert router_settings(("tcp/0.0.0.0:9",)).listen == ("tcp/0.0.0.0:9",)


@pytest.mark.timeout(60)
def test_a_learner_behind_a_router_does_not_listen(tmp_path: Path, procs: Procs) -> None:
    """learner_mode=client: no listener (one on 127.0.0.1:7447 would take a local router's
    port); clients take the config file's connect endpoints when --connect is not given."""
    port = free_port()
    start_router(procs, tmp_path, "--listen", f"tcp/127.0.0.1:{port}")
    net = NetworkConfig(
        learner_mode="client", listen=(f"tcp/127.0.0.1:{port}",), connect=(f"tcp/127.0.0.1:{port}",)
    )
    with open_transport(net, "learner") as t:  # listening on the router's port would fail
        assert [str(x.whatami) for x in t.session.info.transports()] == ["router"]
    with pytest.raises(SessionConfigError, match=r"network\.connect"):
        open_transport(NetworkConfig(learner_mode="client"), "learner")
    cfg = variant("client.json5", tmp_path / "c.json5", **{"7447": str(port)})
    net = NetworkConfig(config_file=str(cfg), listen=("tcp/127.0.0.1:1",))
    with open_transport(net, "actor", wait_s=5) as t:  # the file's endpoint, not listen's
        assert len(list(t.session.info.transports())) == 1


@pytest.mark.timeout(60)
def test_a_client_waiting_for_its_router_stops_when_told(tmp_path: Path, procs: Procs) -> None:
    """A client that waits for a learner not yet up ends its wait on its stop event (what
    `up` relies on: it starts every child at once and may stop them while they wait), and a
    role command stopped with Ctrl-C while it waits exits 130 at once, not after the wait."""
    nobody = (f"tcp/127.0.0.1:{free_port()}",)
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(SessionStoppedError, match="stopped while waiting"):
        open_transport(NetworkConfig(connect=nobody), "actor", wait_s=60, stop=stop)
    assert time.monotonic() - t0 < 5
    argv = [str(EXE), "actor", *SMOKE, "--runs-dir", str(tmp_path / "runs"), "--connect", nobody[0]]
    actor = procs.start("actor", argv)
    wait_for(lambda: "waiting up to" in procs.output(actor), 30, "the actor to wait")
    actor.send_signal(signal.SIGINT)
    assert actor.wait(5) == 130, procs.output(actor)
    assert "Traceback" not in procs.output(actor)


# -- the router command -----------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_router_reports_sessions_and_stops_cleanly_on_sigterm(tmp_path: Path, procs: Procs) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = start_router(procs, tmp_path, "--listen", ep)
    assert f"listening on {ep}" in procs.output(r)
    with client(ep), client(ep):
        wait_for(lambda: "2 sessions (2 client)" in procs.output(r), 10, "the session count")
    wait_for(lambda: "0 sessions" in procs.output(r), 10, "the sessions to leave")
    busy = subprocess.run(
        [str(EXE), "router", "--listen", ep], capture_output=True, text=True, timeout=30
    )
    assert busy.returncode == 1 and "Address already in use" in busy.stderr, busy.stderr
    assert len(busy.stderr.strip().splitlines()) == 1
    t0 = time.monotonic()
    r.send_signal(signal.SIGTERM)
    assert r.wait(10) == 0
    assert time.monotonic() - t0 < 8
    out = procs.output(r)
    assert "stopping" in out and "Traceback" not in out


def test_router_usage_errors_are_one_line(tmp_path: Path) -> None:
    cases = [
        (["--listen", "nonsense"], "--listen"),
        (["--config", "nope.json5"], "--config"),
        (["--config", str(ZDIR / "client.json5")], "router config"),
        (["--interval", "0"], "--interval"),
    ]
    for args, needle in cases:
        r = cli_here("router", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# -- access control on loopback ---------------------------------------------------------------


@pytest.mark.timeout(90)
def test_with_passwords_only_the_right_password_gets_in(
    tmp_path: Path, procs: Procs, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # the configs' relative paths: deploy/zenoh/certs/...
    creds = make_certs(tmp_path / "deploy" / "zenoh" / "certs")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    start_router(procs, tmp_path, "--config", str(ZDIR / "router-auth.json5"), "--listen", ep)
    good = variant("client-auth.json5", tmp_path / "good.json5", **{"CHANGE-ME": creds["mvd"]})
    wrong = variant("client-auth.json5", tmp_path / "wrong.json5", **{"CHANGE-ME": "guess"})
    nouser = variant(
        "client-auth.json5",
        tmp_path / "nouser.json5",
        **{'user: "mvd"': 'user: "eve"', "CHANGE-ME": creds["mvd"]},
    )
    assert_guarded(
        ep, good, [("wrong password", wrong), ("unknown user", nouser), ("no credentials", None)]
    )


@pytest.mark.timeout(90)
def test_with_mutual_tls_only_a_certificate_of_the_ca_gets_in(
    tmp_path: Path, procs: Procs, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    make_certs(tmp_path / "deploy" / "zenoh" / "certs")
    make_certs(tmp_path / "other")  # a CA of its own: valid certificates, wrong signer
    ep = f"tls/127.0.0.1:{free_port()}"
    start_router(procs, tmp_path, "--config", str(ZDIR / "router-tls.json5"), "--listen", ep)
    good = variant("client-tls.json5", tmp_path / "good.json5")
    other = str(tmp_path / "other")
    foreign = variant(
        "client-tls.json5",
        tmp_path / "foreign.json5",
        **{"deploy/zenoh/certs/client": other + "/client"},
    )
    rogue_ca = variant(
        "client-tls.json5", tmp_path / "rogue.json5", **{"deploy/zenoh/certs/": other + "/"}
    )
    no_cert = tmp_path / "nocert.json5"
    no_cert.write_text(
        json.dumps(
            {
                "mode": "client",
                "scouting": {"multicast": {"enabled": False}},
                "transport": {
                    "link": {"tls": {"root_ca_certificate": "deploy/zenoh/certs/ca.pem"}}
                },
            }
        )
    )
    assert_guarded(
        ep,
        good,
        [("foreign client cert", foreign), ("foreign CA", rogue_ca), ("no client cert", no_cert)],
    )
    with pytest.raises(RuntimeError, match="Unable to connect"):  # plain tcp to the tls port
        client(ep.replace("tls/", "tcp/"))
    # the TLS config refuses a plain tcp listener (protocols: ["tls"])
    r = subprocess.run(
        [
            str(EXE),
            "router",
            "--config",
            str(ZDIR / "router-tls.json5"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=tmp_path,
    )
    assert r.returncode == 1 and "Unsupported protocol: tcp" in r.stderr, r.stderr


@pytest.mark.timeout(90)
def test_tls_and_passwords_together(
    tmp_path: Path, procs: Procs, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    creds = make_certs(tmp_path / "deploy" / "zenoh" / "certs")
    ep = f"tls/127.0.0.1:{free_port()}"
    start_router(procs, tmp_path, "--config", str(ZDIR / "router-tls-auth.json5"), "--listen", ep)
    good = variant("client-tls-auth.json5", tmp_path / "good.json5", **{"CHANGE-ME": creds["mvd"]})
    cert_only = variant("client-tls.json5", tmp_path / "cert-only.json5")
    wrong = variant("client-tls-auth.json5", tmp_path / "wrong.json5", **{"CHANGE-ME": "x"})
    assert_guarded(
        ep, good, [("certificate, no password", cert_only), ("certificate, wrong password", wrong)]
    )


# -- two hosts in network namespaces ----------------------------------------------------------


def _learner_done(procs: Procs, p: subprocess.Popen[bytes], timeout: float) -> str:
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"learner did not finish:\n{procs.output(p)[-3000:]}") from None
    out = procs.output(p)
    assert p.returncode == 0, out[-3000:]
    return out


def _check_run(run: Path) -> None:
    last = rows(run / "progress.csv")[-1]
    assert int(last["env_steps"]) >= 400  # the actor's steps, ingested by the learner
    assert int(last["acting_policy_version"]) > 1  # the actor acted with the learner's weights


SMOKE = ("--preset", "smoke", "--run", RUN)


@pytest.mark.timeout(60)
def test_default_sessions_listen_on_loopback_only(
    hosts: Hosts, procs: Procs, tmp_path: Path
) -> None:
    """On host A, the default learner session and the default router accept host A's own
    connections on 127.0.0.1:7447 but refuse host B's at A's address."""
    code = (
        "from protocol.session import open_transport; from mvd.config import NetworkConfig; "
        "import time; t = open_transport(NetworkConfig(), 'learner'); print('up', flush=True);"
        " time.sleep(60)"
    )
    learner = procs.start("learner", [*hosts.on(hosts.a), PY, "-c", code], cwd=REPO)
    wait_for(lambda: "up" in procs.output(learner), 30, "the default learner session")
    assert hosts.reach(hosts.a, "127.0.0.1", 7447)
    assert not hosts.reach(hosts.b, A_IP, 7447)
    assert not hosts.reach(hosts.a, A_IP, 7447)
    learner.kill()
    learner.wait(10)
    r = start_router(procs, tmp_path, prefix=hosts.on(hosts.a))
    assert "listening on tcp/127.0.0.1:7447" in procs.output(r)
    assert hosts.reach(hosts.a, "127.0.0.1", 7447) and not hosts.reach(hosts.b, A_IP, 7447)


@pytest.mark.timeout(240)
def test_two_hosts_router_and_learner_on_a_actor_on_b(
    hosts: Hosts, procs: Procs, tmp_path: Path
) -> None:
    runs = tmp_path / "runs"
    router = start_router(procs, tmp_path, "--listen", "tcp/0.0.0.0:7447", prefix=hosts.on(hosts.a))
    common = (*SMOKE, "--runs-dir", str(runs))
    learner = procs.start(
        "learner",
        [
            *hosts.on(hosts.a),
            str(EXE),
            "learner",
            *common,
            "--set",
            "network.learner_mode=client",
            "--connect",
            "tcp/127.0.0.1:7447",
        ],
        cwd=tmp_path,
    )
    actor = procs.start(
        "actor",
        [*hosts.on(hosts.b), str(EXE), "actor", *common, "--connect", f"tcp/{A_IP}:7447"],
        cwd=tmp_path,
    )
    wait_for(lambda: rows(runs / RUN / "progress.csv"), 90, "the learner's progress")
    status = subprocess.run(
        [
            *hosts.on(hosts.b),
            str(EXE),
            "status",
            *SMOKE,
            "--connect",
            f"tcp/{A_IP}:7447",
            "--wait",
            "10",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    _learner_done(procs, learner, 150)
    assert actor.wait(30) == 0, procs.output(actor)[-3000:]
    _check_run(runs / RUN)
    assert status.returncode == 0, status.stdout + status.stderr
    assert "actor/actor0" in status.stdout and "learner/learner" in status.stdout
    out = procs.output(router)
    assert re.search(rf"\+ client \w+ from tcp/{re.escape(B_IP)}:\d+", out), out  # host B
    assert re.search(r"\+ client \w+ from tcp/127\.0\.0\.1:\d+", out), out  # the learner
    router.send_signal(signal.SIGTERM)
    assert router.wait(10) == 0


@pytest.mark.timeout(240)
def test_two_hosts_learner_as_tls_and_password_router(
    hosts: Hosts, procs: Procs, tmp_path: Path
) -> None:
    """The other README variant: the learner itself is the router, with mutual TLS and a
    password, its certificate naming host A's address; the actor and an evaluator on host B
    dial that address; a client on host B with a wrong password is refused."""
    creds = make_certs(tmp_path / "deploy" / "zenoh" / "certs", A_IP)
    runs = tmp_path / "runs"
    common = (*SMOKE, "--runs-dir", str(runs))
    # QUICK's pace, a budget that outlasts the evaluate below (it joins after the first
    # progress row; the learner ends as soon as no actor or evaluator is left)
    learner = procs.start(
        "learner",
        [
            *hosts.on(hosts.a),
            str(EXE),
            "learner",
            *common,
            *QUICK,
            "--set",
            "total_steps=1500",
            "--listen",
            f"tls/{A_IP}:7447",
            "--set",
            f"network.config_file={ZDIR / 'router-tls-auth.json5'}",
        ],
        cwd=tmp_path,
    )
    cfg = variant("client-tls-auth.json5", tmp_path / "client.json5", **{"CHANGE-ME": creds["mvd"]})
    actor = procs.start(
        "actor",
        [
            *hosts.on(hosts.b),
            str(EXE),
            "actor",
            *common,
            "--connect",
            f"tls/{A_IP}:7447",
            "--set",
            f"network.config_file={cfg}",
        ],
        cwd=tmp_path,
    )
    wait_for(lambda: rows(runs / RUN / "progress.csv"), 90, "the learner's progress")
    # evaluate on host B: runs/RUN/config.json (shared here) names the learner's router file;
    # --set gives this client its own
    evaluate = subprocess.run(
        [
            *hosts.on(hosts.b),
            str(EXE),
            "evaluate",
            *SMOKE,
            "--runs-dir",
            str(runs),
            "--connect",
            f"tls/{A_IP}:7447",
            "--eval-episodes",
            "1",
            "--set",
            f"network.config_file={cfg}",
        ],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=tmp_path,
    )
    wrong = variant("client-tls-auth.json5", tmp_path / "wrong.json5", **{"CHANGE-ME": "nope"})
    refused = subprocess.run(
        [
            *hosts.on(hosts.b),
            str(EXE),
            "status",
            *SMOKE,
            "--connect",
            f"tls/{A_IP}:7447",
            "--set",
            f"network.config_file={wrong}",
            "--wait",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    _learner_done(procs, learner, 150)
    assert actor.wait(30) == 0, procs.output(actor)[-3000:]
    _check_run(runs / RUN)
    assert evaluate.returncode == 0 and "all: env step" in evaluate.stdout, evaluate.stderr[-2000:]
    assert refused.returncode == 1 and "Unable to connect" in refused.stderr, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_a_client_gives_up_on_its_router_after_network_router_wait_s(
    tmp_path: Path, procs: Procs
) -> None:
    """`network.router_wait_s` bounds a role's wait for the learner at start: it exits with an
    error that names the endpoints (its supervisor or engine starts it again), not after 120 s."""
    nobody = f"tcp/127.0.0.1:{free_port()}"
    argv = [
        str(EXE),
        "actor",
        *SMOKE,
        "--runs-dir",
        str(tmp_path / "runs"),
        "--connect",
        nobody,
        "--set",
        "network.router_wait_s=2",
    ]
    t0 = time.monotonic()
    actor = procs.start("actor", argv)
    code = actor.wait(30)
    said = procs.output(actor)
    assert code not in (0, 130) and time.monotonic() - t0 < 25, (code, said)
    assert "waiting up to 2 s" in said and nobody in said, said
    assert "Traceback" not in said, said
