"""Joining a run on another host (issue 16): no run folder here, `--connect` only; the config
comes from the learner's queryable `mvd/<run>/config` (a `RunInfo`), over a real Zenoh session
on loopback standing in for the learner's router."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from cluster_helpers import cli_here
from protocol_helpers import endpoint, free_port

from deploy import runs as r
from mvd.config import ConfigError, apply_overrides, preset
from mvd.golden import code_version
from protocol import RunInfo, ZenohSettings, ZenohTransport, encode, keys

pytestmark = pytest.mark.timeout(90)
EXE = Path(sys.executable).with_name("mvd-cluster")


@pytest.fixture
def learner() -> Iterator[tuple[str, dict[str, bytes]]]:
    """A router session on a free port answering `config_key(run)` for each run in the dict
    (tests fill it); yields (its endpoint, that dict)."""
    ep = endpoint(free_port())
    served: dict[str, bytes] = {}
    t = ZenohTransport(ZenohSettings(mode="router", listen=(ep,), close_timeout_s=5.0))
    for run in ("far", "rogue", "foreign"):
        t.serve_latest(keys.config_key(run), lambda run=run: served.get(run))  # type: ignore[misc]
    try:
        yield ep, served
    finally:
        t.close()


def far_config(**over: object) -> str:
    cfg = apply_overrides(
        preset("smoke"),
        {
            "run_id": "far",
            "seed": 7,
            "evaluator.eval_episodes": 3,
            "runs_dir": "/elsewhere/runs",
            "network.listen": "tcp/10.9.9.9:7000",
            **over,
        },
    )
    return json.dumps(cfg.to_dict())


def info(run: str, config: str, version: str | None = None) -> bytes:
    return encode(
        RunInfo(
            run_id=run,
            sender="learner",
            seq=0,
            config=config,
            code_version=version or code_version(),
        )
    )


def test_the_learners_config_with_this_hosts_network_and_folders(
    tmp_path: Path, learner: tuple[str, dict[str, bytes]], capsys: pytest.CaptureFixture[str]
) -> None:
    ep, served = learner
    served["far"] = info("far", far_config(), version="0123456789ab")
    cfg = r.join_config(
        str(tmp_path), "far", None, None, None, connect=ep, role="evaluator", eval_episodes=2
    )
    assert (cfg.run_id, cfg.seed, cfg.env.task) == ("far", 7, "smoke")
    assert cfg.evaluator.eval_episodes == 2  # the command's own option over the learner's
    assert cfg.network.connect == (ep,) and cfg.network.listen != ("tcp/10.9.9.9:7000",)
    assert cfg.runs_dir == str(tmp_path)  # files stay on this host
    assert "learner runs update code 0123456789ab" in capsys.readouterr().err
    # the same with a preset that agrees with the run; one that contradicts it is refused
    served["far"] = info("far", far_config(seed=0))
    assert r.join_config(str(tmp_path), "far", "smoke", None, None, connect=ep).seed == 0
    served["far"] = info("far", far_config())
    with pytest.raises(
        ConfigError,
        match=r"--preset smoke contradicts run far's config .* seed "
        r"is 7 in the run, 0 in the preset",
    ):
        r.join_config(str(tmp_path), "far", "smoke", None, None, connect=ep)
    # a config this build cannot load names the likely cause
    served["far"] = info("far", json.dumps({"agent": {"no_such_field": 1}}))
    with pytest.raises(ConfigError, match=r"does not load here .* same version on both hosts"):
        r.join_config(str(tmp_path), "far", None, None, None, connect=ep)


def test_no_answer_or_a_bad_one_is_never_taken_for_the_config(
    tmp_path: Path,
    learner: tuple[str, dict[str, bytes]],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ep, served = learner
    monkeypatch.setattr(r, "JOIN_WAIT_S", 1.0)  # each case asks again for a second
    served["rogue"] = b"MVD\x08not msgpack"
    served["foreign"] = info("far", far_config())  # another run's config on this run's key
    for run in ("nobody", "rogue", "foreign"):
        with pytest.raises(ConfigError, match=f"nothing at {ep} serves run {run}'s config"):
            r.join_config(str(tmp_path), run, None, None, None, connect=ep)
    # --preset is the fallback, said on stderr
    cfg = r.join_config(str(tmp_path), "nobody", "smoke", None, None, connect=ep)
    assert (cfg.run_id, cfg.env.task, cfg.network.connect) == ("nobody", "smoke", (ep,))
    err = capsys.readouterr().err
    assert "waiting up to 1 s for run nobody's learner to send its config" in err
    assert "did not send its config; joining with --preset smoke" in err


def test_a_learner_that_is_starting_is_waited_for(
    tmp_path: Path, learner: tuple[str, dict[str, bytes]]
) -> None:
    ep, served = learner
    threading.Timer(1.5, lambda: served.update(far=info("far", far_config()))).start()
    assert r.join_config(str(tmp_path), "far", None, None, None, connect=ep).seed == 7


def test_nothing_at_the_endpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(r, "JOIN_WAIT_S", 1.0)
    ep = endpoint(free_port())
    with pytest.raises(ConfigError, match=f"no run folder here, and cannot reach {ep}"):
        r.join_config(str(tmp_path), "far", None, None, None, connect=ep)


def test_a_router_bridges_a_loopback_run_to_other_hosts(
    tmp_path: Path, learner: tuple[str, dict[str, bytes]]
) -> None:
    """`router --run far` connects to the run's learner from its endpoints.json; a client of the
    router (the other host's side) gets the config through it."""
    ep, served = learner
    served["far"] = info("far", far_config())
    folder = tmp_path / "far"
    folder.mkdir()
    r.write_endpoints(folder, apply_overrides(preset("smoke"), {"network.listen": ep}))
    bridge = endpoint(free_port())
    router = subprocess.Popen(
        [str(EXE), "router", "--run", "far", "--runs-dir", str(tmp_path), "--listen", bridge],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        cfg = r.join_config(str(tmp_path / "other-host"), "far", None, None, None, connect=bridge)
        assert cfg.seed == 7 and cfg.network.connect == (bridge,)
    finally:
        router.send_signal(signal.SIGINT)
        out, _ = router.communicate(timeout=30)
    assert router.returncode == 0, out
    missing = cli_here("router", "--run", "nope", "--runs-dir", str(tmp_path))
    assert missing.returncode == 2 and "nope/endpoints.json is missing" in missing.stderr
