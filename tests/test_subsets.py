"""Any-subset evaluation: z is built from exactly the cameras named, the evaluator renders and
acts on those only, `--evaluators subsets` spawns one evaluator per non-empty subset, and the
CLI refuses cameras the run does not have."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from cluster_helpers import cli_here

from actors.evaluator import Evaluator, camera_subset, onlooker_subset
from deploy.supervisor import Supervisor
from learner.core import Learner
from mvd.agents import Policy
from mvd.config import Method, camera_set_name, eval_camera_sets, preset
from mvd.envs.specs import PANDA_CAMERAS
from mvd.types import ObsSpec

EXE = Path(sys.executable).with_name("mvd-cluster")
FP, FRONT, SIDE = PANDA_CAMERAS
TINY = preset("smoke").agent  # small nets; the spec below gives them three Panda cameras


def three_camera_policy(method: Method = "mvd") -> Policy:
    spec = ObsSpec(cameras=PANDA_CAMERAS, image_shape=(3, 16, 16), action_dim=3)
    return Policy(replace(TINY, method=method), spec, seed=0)


def observation(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, (3, 16, 16), dtype=np.uint8) for c in PANDA_CAMERAS}


def z_at(policy: Policy, state: torch.Tensor, obs: dict[str, np.ndarray], cams: Any) -> Any:
    """z for `obs` with the act generator at `state` (the same camera draw every time)."""
    policy.generator.set_state(state)
    return policy.representation(obs, cameras=cams)


@pytest.mark.parametrize("method", ["mvd", "mvd_shared_only"])
def test_z_comes_only_from_the_evaluated_cameras(method: Method) -> None:
    policy = three_camera_policy(method)
    subset = (FP, SIDE)
    obs = observation(0)
    changed = {c: {**obs, c: 255 - obs[c]} for c in PANDA_CAMERAS}
    moved_by = {FP: 0, SIDE: 0}
    for _ in range(24):  # 24 draws of the camera pair from the subset
        state = policy.generator.get_state()
        z = z_at(policy, state, obs, subset)
        # the camera outside the subset: its pixels change nothing, whatever the draw
        assert torch.equal(z, z_at(policy, state, changed[FRONT], subset))
        # both evaluated cameras changed: z always changes (it is built from them only)
        both = {**obs, FP: changed[FP][FP], SIDE: changed[SIDE][SIDE]}
        assert not torch.equal(z, z_at(policy, state, both, subset))
        for c in subset:
            moved_by[c] += not torch.equal(z, z_at(policy, state, changed[c], subset))
        policy.generator.set_state(state)
        policy.representation(obs, cameras=subset)  # advance: the next draw
    assert moved_by[FP] > 0 and moved_by[SIDE] > 0, moved_by  # each one is used


def test_one_camera_uses_it_for_both_parts_and_acts_the_same_without_the_others() -> None:
    policy = three_camera_policy()
    obs = observation(1)
    only = {FRONT: obs[FRONT]}
    a = policy.act(obs, cameras=(FRONT,), deterministic=True)
    b = policy.act(only, deterministic=True)  # cameras=None: those present in obs
    np.testing.assert_array_equal(a, b)
    s = policy.encoders["shared"](torch.as_tensor(obs[FRONT])[None])
    p = policy.encoders["private"](torch.as_tensor(obs[FRONT])[None])
    assert torch.equal(policy.representation(only), torch.cat([s, p], -1)[0])
    with pytest.raises(ValueError, match="unknown camera"):
        policy.act(obs, cameras=("cam_z",))


class Spy:
    def __init__(self, act: Any) -> None:
        self.act = act
        self.calls: list[tuple[tuple[str, ...], tuple[str, ...]]] = []

    def __call__(self, obs: Any, proprio: Any = None, **kw: Any) -> np.ndarray:
        self.calls.append((tuple(kw["cameras"]), tuple(k for k in obs if k != "proprio")))
        return self.act(obs, proprio, **kw)


def test_camera_subsets_follow_the_run_order_and_must_be_training_cameras() -> None:
    assert camera_subset((SIDE, FP), PANDA_CAMERAS) == (FP, SIDE)
    assert camera_set_name(camera_subset((SIDE, FRONT, FP), PANDA_CAMERAS), PANDA_CAMERAS) == "all"
    for bad in [(), ("cam_z",), (FP, FP)]:
        with pytest.raises(ValueError, match="non-empty subset"):
            camera_subset(bad, PANDA_CAMERAS)


def test_onlookers_follow_the_task_order_and_must_be_cameras_the_policy_is_not_given() -> None:
    assert onlooker_subset((SIDE, FRONT), PANDA_CAMERAS, (FP,)) == (FRONT, SIDE)
    assert onlooker_subset((), PANDA_CAMERAS, PANDA_CAMERAS) == ()
    for bad in [(FP,), ("cam_z",), (SIDE, SIDE)]:
        with pytest.raises(ValueError, match="other than the evaluated ones"):
            onlooker_subset(bad, PANDA_CAMERAS, (FP,))


@pytest.mark.parametrize("cameras", [("cam_b",), ("cam_a",), ("cam_a", "cam_b")])
def test_evaluator_renders_and_acts_on_exactly_its_cameras(tmp_path: Path, cameras: Any) -> None:
    cfg = preset("smoke", runs_dir=str(tmp_path))
    ev = Evaluator(cfg, cameras)
    want = cameras
    assert ev.cameras == want and ev.camera_set == camera_set_name(want, ("cam_a", "cam_b"))
    assert set(ev.env.observation_space.spaces) == set(want)
    learner = Learner(cfg, ev.spec)
    ev.on_weights(learner.weights_message())
    ev.on_progress(learner.progress_message({}))
    spy = Spy(ev.policy.act)
    ev.policy.act = spy  # type: ignore[method-assign]
    r = ev.evaluate(episodes=1)
    assert spy.calls and all(c == want and keys == want for c, keys in spy.calls)
    assert r.cameras == want and r.fail_schedule == ""
    ev.close()


def test_evaluators_subsets_spawns_one_evaluator_per_non_empty_subset(tmp_path: Path) -> None:
    cfg = preset("panda-reach", runs_dir=str(tmp_path), evaluator={"camera_sets": ("subsets",)})
    sets = eval_camera_sets(cfg)
    assert len(sets) == 7 and len(set(sets)) == 7 and PANDA_CAMERAS in sets
    sup = Supervisor(cfg)
    names = sorted(c.name for c in sup.evaluators)
    assert names == sorted(
        [
            "eval-all",
            f"eval-{FP}",
            f"eval-{FRONT}",
            f"eval-{SIDE}",
            f"eval-{FP}+{FRONT}",
            f"eval-{FP}+{SIDE}",
            f"eval-{FRONT}+{SIDE}",
        ]
    )
    side = next(c for c in sup.evaluators if c.name == f"eval-{FP}+{SIDE}")
    assert side.argv[side.argv.index("--cameras") + 1] == f"{FP},{SIDE}"


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["evaluate", "--cameras", "cam_z"], "--cameras"),
        (["evaluate", "--cameras", ","], "--cameras"),
        (["evaluate", "--fail", "cam_a@9-3"], "--fail"),
        (["evaluate", "--fail", "cam_z@3"], "--fail"),
        (["up", "--fail", "cam_a@"], "--fail"),
        (["up", "--fail", "random:p=2"], "--fail"),
    ],
)
def test_cli_rejects_bad_cameras_and_schedules_in_one_line(
    tmp_path: Path, args: list[str], option: str
) -> None:
    common = ["--preset", "smoke", "--run", "nope", "--runs-dir", str(tmp_path)]
    out = cli_here(*args, *common)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and option in lines[0], out.stderr
