"""Exported policies (safetensors + config.json + model card), the run's best policy, and
offline evaluation, on one tiny serial smoke run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from cluster_helpers import cli_here
from rich.console import Console

from actors.best_policy import offer_best
from actors.offline import (
    OFFLINE_COLUMNS,
    SetProgress,
    evaluate_offline,
    export_policy,
    offline_cost,
)
from actors.policy_server import PolicyServer, load_policy
from deploy.commands.evaluate import live_table
from deploy.serial import run_serial
from mvd import Policy, export
from mvd.agents import make_agent
from mvd.checkpoint import load_latest
from mvd.config import RunConfig, decisions_per_episode, preset
from mvd.envs import make_from_config
from mvd.export import (
    BEST_POLICY_FILE,
    PolicyFileError,
    best_score,
    read_metadata,
    read_policy_dir,
)
from mvd.runlog import EVAL_COLUMNS, CsvLog
from protocol import ActReply, ActRequest, decode, encode
from protocol.messages import EvalResult

RUN = "exp"
CAMS = ("cam_a", "cam_b")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished serial smoke run (400 env steps, evaluations at 0, 200, 400), its learner on
    channels_last kernels (the bf16 presets' layout; exported policies act in NCHW)."""
    runs = tmp_path_factory.mktemp("runs")
    cfg = preset("smoke", run_id=RUN, runs_dir=str(runs), agent={"channels_last": True})
    run_serial(cfg, show_progress=False)
    return runs / RUN


def observations(cfg: RunConfig, n: int) -> list[dict[str, np.ndarray]]:
    env = make_from_config(cfg.env, seed=7, task_seed=cfg.seed)
    obs, _ = env.reset(seed=7)
    out = []
    rng = np.random.default_rng(0)
    for _ in range(n):
        out.append({c: np.array(obs[c]) for c in CAMS})
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
    env.close()
    return out


def test_export_writes_safetensors_config_and_a_model_card(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "policy"
    r = cli_here("export", str(run), "--out", str(out))
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == ["README.md", "config.json", "policy.safetensors"]
    config = json.loads((out / "config.json").read_text())
    assert config["format"] == "mvd-policy" and config["dtype"] == "float32"
    pol = config["policy"]
    assert pol["cameras"] == list(CAMS) and pol["image_shape"] == [3, 16, 16]
    assert pol["frame_stack"] == 1 and pol["proprio_dim"] == 0 and pol["method"] == "mvd"
    assert config["run_config"]["run_id"] == RUN
    prov = config["provenance"]
    assert prov["source"] == "best" and prov["evaluation"]["camera_set"] == "all"
    assert len(prov["commit"].split("+")[0]) == 40
    meta = read_metadata(out / "policy.safetensors")
    assert meta["format"] == "mvd-policy" and meta["dtype"] == "float32"
    card = (out / "README.md").read_text()
    for needle in ("smoke", "`cam_a`", "env steps", "| all |", "| cam_b |", prov["commit"]):
        assert needle in card, needle


def test_policy_load_acts_bitwise_as_the_learners_policy(run: Path, tmp_path: Path) -> None:
    """--last: the newest checkpoint's encoders + actor. export.load acts bitwise as the policy
    the learner's broadcast of those weights gives actors and evaluators, for every camera
    subset, deterministic and sampled (the act generators are seeded alike); and as the
    learner's agent itself up to float rounding (its encoders run channels_last kernels)."""
    loaded, _ = export_policy(run, tmp_path / "last", last=True)
    found = load_latest(run / "checkpoints")
    assert found is not None
    path, state = found
    cfg = RunConfig.from_dict(state["config"])
    assert loaded.path == path and loaded.version == state["counters"]["policy_version"]
    assert cfg.agent.channels_last
    for deterministic in (True, False):
        agent = make_agent(cfg.agent, loaded.policy.spec, seed=cfg.seed)
        agent.load_state_dict(state["agent"])
        broadcast = Policy(cfg.agent, loaded.policy.spec, seed=cfg.seed)
        broadcast.load_tensors(agent.policy_tensors())  # what Actor/Evaluator.on_weights do
        policy = export.load(tmp_path / "last")
        for obs in observations(cfg, 6):
            for cams in (CAMS, ("cam_a",), ("cam_b",)):
                seen = {c: obs[c] for c in cams}
                want = broadcast.act(seen, deterministic=deterministic)
                got = policy.act(seen, deterministic=deterministic)
                assert got.dtype == np.float32 and np.array_equal(got, want), (cams, got, want)
                learner = agent.act(seen, deterministic=deterministic)
                np.testing.assert_allclose(got, learner, rtol=0, atol=1e-5)


def test_bfloat16_export_halves_the_file_and_acts_close(run: Path, tmp_path: Path) -> None:
    export_policy(run, tmp_path / "f32", last=True)
    export_policy(run, tmp_path / "bf16", last=True, dtype="bfloat16")
    f32, bf16 = (tmp_path / d / "policy.safetensors" for d in ("f32", "bf16"))
    assert bf16.stat().st_size < 0.6 * f32.stat().st_size
    assert read_policy_dir(tmp_path / "bf16").dtype == "bfloat16"
    a, b = export.load(tmp_path / "f32"), export.load(tmp_path / "bf16")
    assert all(v.dtype == torch.float32 for v in b.tensors().values())
    obs = observations(preset("smoke"), 1)[0]
    np.testing.assert_allclose(
        a.act(obs, cameras=("cam_a",), deterministic=True),
        b.act(obs, cameras=("cam_a",), deterministic=True),
        atol=0.1,
    )


def test_any_subset_of_the_training_cameras_acts_and_others_are_refused(
    run: Path, tmp_path: Path
) -> None:
    export_policy(run, tmp_path / "p")
    policy = export.load(tmp_path / "p")
    obs = observations(preset("smoke"), 1)[0]
    for cams in (("cam_a",), ("cam_b",), CAMS):
        action = policy.act({c: obs[c] for c in cams}, deterministic=True)
        assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    with pytest.raises(ValueError, match="no training camera"):
        policy.act({"cam_z": obs["cam_a"]})
    with pytest.raises(ValueError, match="uint8"):
        policy.act({"cam_a": obs["cam_a"][:, :8]})


def test_policy_save_writes_a_folder_that_loads_back(run: Path, tmp_path: Path) -> None:
    loaded = load_policy(run)
    export.save(loaded.policy, tmp_path / "saved", loaded.cfg, dtype="float32")
    again = export.load(tmp_path / "saved")
    for k, v in loaded.policy.tensors().items():
        assert torch.equal(v, again.tensors()[k]), k
    assert (tmp_path / "saved" / "README.md").is_file()


def test_the_best_policy_is_the_best_all_camera_evaluation(run: Path, tmp_path: Path) -> None:
    rows = [r for r in CsvLog(run / "eval.csv", EVAL_COLUMNS).read() if r["camera_set"] == "all"]
    best = max(rows, key=lambda r: (float(r["success_rate"]), float(r["mean_return"])))
    loaded = load_policy(run, best=True)
    assert loaded.path == run / "checkpoints" / BEST_POLICY_FILE
    assert loaded.provenance is not None and loaded.provenance.source == "best"
    assert loaded.version == int(best["policy_version"])
    assert loaded.provenance.env_steps == int(best["env_step"])
    # without --last, export takes it; an exported folder exports again (here to bfloat16)
    export_policy(run, tmp_path / "b")
    again, _ = export_policy(tmp_path / "b", tmp_path / "c", dtype="bfloat16")
    assert again.version == loaded.version


def result(success: float, ret: float, cameras: tuple[str, ...] = CAMS, fail: str = "") -> Any:
    return EvalResult(
        run_id=RUN,
        sender="eval-all",
        seq=1,
        policy_version=int(100 * success + ret),
        env_step=10,
        camera_set="all" if len(cameras) == 2 else cameras[0],
        cameras=cameras,
        episodes=2,
        mean_return=ret,
        std_return=0.0,
        success_rate=success,
        any_success_rate=success,
        fail_schedule=fail,
        wall_s=0.1,
    )


def test_offer_best_keeps_the_better_of_all_camera_evaluations_only(tmp_path: Path) -> None:
    cfg = preset("smoke", run_id=RUN, runs_dir=str(tmp_path))
    path = tmp_path / "best.safetensors"
    policy = Policy(cfg.agent, load_policy_spec(cfg), seed=0)
    offer = lambda r: offer_best(cfg, r, policy.tensors, updates=5, path=path)  # noqa: E731
    assert offer(result(0.5, -10.0))
    assert not offer(result(0.5, -11.0))  # same success, lower return
    assert not offer(result(0.5, -10.0))  # equal: the first stays
    assert not offer(result(1.0, 0.0, cameras=("cam_a",)))  # not every camera
    assert not offer(result(1.0, 0.0, fail="cam_a@3"))  # a camera failing
    assert best_score(path) == (0.5, -10.0)
    assert offer(result(0.5, -9.0)) and offer(result(1.0, -20.0))
    assert best_score(path) == (1.0, -20.0)


def load_policy_spec(cfg: RunConfig) -> Any:
    from mvd.envs import obs_spec_of

    return obs_spec_of(cfg.env)


def test_serve_accepts_an_exported_folder(run: Path, tmp_path: Path) -> None:
    export_policy(run, tmp_path / "p")
    loaded = load_policy(tmp_path / "p")
    local = export.load(tmp_path / "p")
    server = PolicyServer(loaded.policy, run_id=loaded.cfg.run_id, version=loaded.version)
    obs = observations(preset("smoke"), 1)[0]
    req = ActRequest(run_id=RUN, sender="robot", seq=0, frames={"cam_b": obs["cam_b"]})
    reply = decode(server.handle(encode(req)), expected_run=RUN, expect=ActReply)
    assert isinstance(reply, ActReply) and reply.error == ""
    assert np.array_equal(reply.action, local.act({"cam_b": obs["cam_b"]}, deterministic=True))
    assert reply.policy_version == loaded.version


def test_bad_folders_give_a_clear_error(run: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PolicyFileError, match=r"config\.json is missing"):
        export.load(empty)
    with pytest.raises(PolicyFileError, match="not a folder"):
        export.load(tmp_path / "nothing")
    half = tmp_path / "half"
    export_policy(run, half)
    (half / "policy.safetensors").unlink()
    with pytest.raises(PolicyFileError, match=r"policy\.safetensors is missing"):
        export.load(half)
    broken = tmp_path / "broken"
    export_policy(run, broken)
    (broken / "policy.safetensors").write_bytes(b"\x08" + b"\x00" * 7 + b"{nope")
    with pytest.raises(PolicyFileError, match="not a readable safetensors"):
        export.load(broken)
    with pytest.raises(PolicyFileError, match=r"policy\.safetensors is missing"):
        load_policy(half)  # serve, evaluate --checkpoint, video: the same message
    for args in (
        ["export", str(half), "--out", str(tmp_path / "o")],
        ["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")],
        ["export", str(run), "--out", str(tmp_path / "o"), "--dtype", "float16"],
        ["serve", str(broken)],
    ):
        r = cli_here(*args)  # each refused before anything starts
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr


def test_offline_evaluation_reproduces_the_live_evaluators_numbers(run: Path) -> None:
    """The final live evaluation (the 3rd: env seeds run seed + 10**6 + 2000) of the newest
    checkpoint's weights, replayed offline: single cameras draw nothing from the act generator,
    so their returns match eval.csv to its printed precision."""
    loaded = load_policy(run)
    rows = CsvLog(run / "eval.csv", EVAL_COLUMNS).read()
    final = {r["camera_set"]: r for r in rows if int(r["env_step"]) == 400}
    seen: list[list[tuple[str, int, bool]]] = []

    def on_progress(ps: list[SetProgress]) -> None:
        seen.append([(p.camera_set, p.done, p.started is not None) for p in ps])

    results = evaluate_offline(
        loaded, [("cam_a",), ("cam_b",)], seed=10**6 + 2000, on_progress=on_progress
    )
    for r in results:
        want = final[r.camera_set]
        assert int(want["policy_version"]) == r.policy_version
        assert r.episodes == int(want["episodes"])
        assert f"{r.mean_return:.6g}" == want["mean_return"], (r, want)
    # what a live table shows: each set as it begins, then after each of its episodes
    n = results[0].episodes
    assert seen[0] == [("cam_a", 0, True), ("cam_b", 0, False)]
    assert seen[n] == [("cam_a", n, True), ("cam_b", 0, False)]
    assert seen[-1] == [("cam_a", n, True), ("cam_b", n, True)] and len(seen) == 2 * (n + 1)
    table = live_table([SetProgress("cam_a", 4, [-1.0, -3.0], [True, False], [True, True])])
    console = Console(width=120, record=True)
    console.print(table)
    assert "│ cam_a      │ 2/4      │ 0.50    │ 1.00             │ -2.00  │ waiting │" in (
        console.export_text()
    )


def test_evaluate_checkpoint_prints_the_table_and_writes_a_csv(run: Path, tmp_path: Path) -> None:
    csv = tmp_path / "offline.csv"
    r = cli_here(
        "evaluate",
        "--checkpoint",
        str(run),
        "--last",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--cameras",
        "all",
        "--cameras",
        "cam_b",
        "--fail",
        "cam_a@4",
        "--csv",
        str(csv),
    )
    assert r.returncode == 0, r.stderr
    assert "offline evaluation" in r.stdout and "cam_a@4" in r.stdout
    # what it will cost, before it starts: 2 sets x 2 episodes x 20 steps, 3 cameras' images
    assert "2 camera set(s) x 2 episodes of up to 20 env steps (80 env steps, 120 camera" in (
        r.stderr
    )
    assert " s on this machine (" in r.stderr and "timed on 3 decisions just now" in r.stderr
    # not a terminal: a line per camera set as it ends, in the order evaluated
    ended = [ln.split(":")[0] for ln in r.stderr.splitlines() if " episodes, success " in ln]
    assert ended == ["all", "cam_b"], r.stderr
    rows = CsvLog(csv, OFFLINE_COLUMNS).read()
    assert [row["camera_set"] for row in rows] == ["all", "cam_b"]
    assert all(row["seed"] == "5" and row["episodes"] == "2" for row in rows)
    assert list(rows[0]) == list(OFFLINE_COLUMNS)
    bad = cli_here("evaluate", "--checkpoint", str(run), "--cameras", "cam_z")
    assert bad.returncode == 2 and "--cameras" in bad.stderr
    assert all(row["actions"] == "deterministic" for row in rows)
    live = cli_here("evaluate", "--run", "x", "--sampled")
    assert live.returncode == 2 and "--sampled is invalid here" in live.stderr


def test_offline_cost_times_a_few_decisions_and_counts_what_the_evaluation_plays(
    run: Path,
) -> None:
    loaded = load_policy(run, best=False)
    sets = [CAMS, ("cam_b",)]
    d = decisions_per_episode(loaded.cfg)
    c = offline_cost(loaded, sets, 3)
    assert (c.decisions, c.images, c.probed) == (2 * 3 * d, 3 * 3 * d, 3)
    # each set's episodes cost their images, their resets and one construction of its env
    assert c.image_s > 0 and c.seconds > c.images * c.image_s
    more = offline_cost(loaded, sets, 3, probe_decisions=10 * d)  # more than an episode has
    assert 1 <= more.probed <= d - 1


def test_sampled_actions_are_seeded_and_differ_from_the_deterministic_ones(run: Path) -> None:
    """`evaluate --sampled`: the policy's sampled actions (the seeded act-time generator of a
    fresh evaluator), reproducible, and not the deterministic tanh(mu)."""
    loaded = load_policy(run)
    kw: dict[str, Any] = {"episodes": 3, "seed": 7}
    (det,) = evaluate_offline(loaded, [("cam_a",)], **kw)
    (s1,) = evaluate_offline(load_policy(run), [("cam_a",)], **kw, deterministic=False)
    (s2,) = evaluate_offline(load_policy(run), [("cam_a",)], **kw, deterministic=False)
    assert s1.mean_return == s2.mean_return
    assert s1.mean_return != det.mean_return


@pytest.mark.parametrize("cmd", ["export", "video", "evaluate"])
def test_new_commands_have_help(cmd: str) -> None:
    r = cli_here(cmd, "--help")
    assert r.returncode == 0 and "Usage" in r.stdout
