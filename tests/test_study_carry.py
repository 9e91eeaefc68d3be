"""A study run outlives its machine (experiments/study_carry.py): the report's slim carry of a
real learner's checkpoint, restored into a new run folder, resumes that learner's networks and
counters with the CSVs cut at its step; a lost state directory goes on from it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from actors.actor import Actor
from experiments.records import RunRecord
from experiments.study import load_study
from experiments.study_carry import (
    CHECKPOINT,
    META,
    CarryError,
    carry_dir,
    drop_carry,
    read_carry,
    restore_carry,
    write_carry,
)
from experiments.study_state import StudyState, new_state
from learner.core import Learner
from mvd.agents.state import TARGETS
from mvd.config import RunConfig, preset, save_config
from mvd.runlog import EVAL_COLUMNS, CsvLog
from protocol import decode, encode
from protocol.messages import TransitionChunk

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def _trained(tmp_path: Path) -> tuple[RunConfig, Learner, Path]:
    """A smoke learner after 280 env steps and its updates, checkpointed with its replay in a
    run folder (state/runs/<run>/) whose CSVs go on past the checkpoint."""
    runs = tmp_path / "state" / "runs"
    cfg = preset(
        "smoke",
        runs_dir=str(runs),
        run_id="smoke-mvd-s0",
        actor={"chunk_steps": 7},
        learner={"init_steps": 60},
    )
    learner = Learner(cfg, Actor(cfg, 0).spec)
    actor = Actor(cfg, 0)
    while learner.counters.env_steps < 280:
        chunk = actor.step()
        if chunk is not None:
            wired = decode(encode(chunk))
            assert isinstance(wired, TransitionChunk)
            learner.ingest(wired)
            while learner.may_update():
                learner.maybe_update()
    actor.close()
    folder = runs / cfg.run_id
    learner.save_checkpoint(folder / "checkpoints")
    save_config(cfg, folder / "config.json")
    return cfg, learner, folder


def _csvs_to(folder: Path, last_step: int) -> None:
    """The run's CSVs, with rows every 100 env steps up to `last_step` (past its checkpoint)."""
    steps = range(0, last_step + 1, 100)
    (folder / "progress.csv").write_text(
        "time,env_steps,updates\n" + "".join(f"{s},{s},{max(0, s - 60)}\n" for s in steps)
    )
    (folder / "episodes.csv").write_text(
        "time,env_steps,actor\n" + "".join(f"{s},{s},a\n" for s in steps)
    )
    log = CsvLog(folder / "eval.csv", EVAL_COLUMNS)
    for s in steps:
        log.append({"env_step": s, "camera_set": "all", "episodes": 2, "success_rate": 0.0})
    with (folder / "progress.csv").open("a") as f:
        f.write("1.5,1")  # a row being written as the carry reads the file: left out


def test_a_carry_resumes_the_learner_without_its_replay(tmp_path: Path) -> None:
    cfg, learner, folder = _trained(tmp_path)
    results = tmp_path / "results"
    _csvs_to(folder, 500)
    carry = write_carry(folder, results, "v1", every=1000)
    assert carry is not None
    assert (carry.env_steps, carry.updates) == (280, learner.counters.updates)
    d = carry_dir(results, folder.name)
    assert read_carry(results, folder.name) == carry
    assert json.loads((d / META).read_text())["checkpoint"] == carry.checkpoint
    full = sum(p.stat().st_size for p in (folder / "checkpoints").glob("learner-*"))
    assert carry.bytes == (d / CHECKPOINT).stat().st_size < 0.5 * full  # no replay, targets..
    # the CSVs as they were, cut at the checkpoint's env steps
    for name, column in (("progress.csv", "env_steps"), ("episodes.csv", "env_steps")):
        assert [int(r[column]) for r in CsvLog(d / name, [column]).read()] == [0, 100, 200]
    assert [int(r["env_step"]) for r in CsvLog(d / "eval.csv", EVAL_COLUMNS).read()] == [
        0,
        100,
        200,
    ]
    # once per `every` env steps: the same checkpoint again writes nothing, even at every=0
    assert write_carry(folder, results, "v1", every=1000) is None
    assert write_carry(folder, results, "v1", every=0) is None
    assert write_carry(folder, results, "v2", every=1000) is not None  # a new code version does
    assert sorted(p.name for p in d.parent.iterdir()) == [folder.name]  # no .tmp/.old left

    # the machine goes: a new run folder from the carry
    new = tmp_path / "new-state" / "runs" / folder.name
    assert restore_carry(results, folder.name, new, "v1") is None  # another code version's
    restored = restore_carry(results, folder.name, new, "v2")
    assert restored is not None and restored.env_steps == 280
    assert (new / "config.json").read_bytes() == (folder / "config.json").read_bytes()
    assert [int(r["env_steps"]) for r in CsvLog(new / "progress.csv", ["env_steps"]).read()] == [
        0,
        100,
        200,
    ]
    with pytest.raises(CarryError, match="exists already"):
        restore_carry(results, folder.name, new, "v2")

    resumed = Learner(cfg, learner.spec)
    said: list[str] = []
    assert resumed.resume(new / "checkpoints", log=said.append) is not None
    c = learner.counters
    assert resumed.counters == dataclasses.replace(c, refill_until=c.env_steps + 60)
    assert len(resumed.replay) == 0 and not resumed.may_update()
    assert any("is slim" in s for s in said) and any("no update before 340" in s for s in said)
    online = learner.agent.state.modules()
    for name, mod in resumed.agent.state.modules().items():
        want = online[TARGETS.get(name, name)].state_dict()
        assert all(torch.equal(v, want[k]) for k, v in mod.state_dict().items()), name


def test_a_carry_that_does_not_check_out_writes_nothing(tmp_path: Path) -> None:
    _, _, folder = _trained(tmp_path)
    results = tmp_path / "results"
    assert write_carry(folder, results, "v1", every=1) is not None
    pt = carry_dir(results, folder.name) / CHECKPOINT
    data = bytearray(pt.read_bytes())
    data[len(data) // 2] ^= 0xFF
    pt.write_bytes(bytes(data))
    new = tmp_path / "new" / folder.name
    with pytest.raises(CarryError, match="SHA-256"):
        restore_carry(results, folder.name, new, "v1")
    assert not new.exists() and not new.parent.exists()
    assert drop_carry(results, folder.name) and read_carry(results, folder.name) is None
    assert not drop_carry(results, folder.name)


def test_a_lost_state_goes_on_from_the_carried_runs(tmp_path: Path) -> None:
    study = load_study(STUDIES / "panda-reach-32px.toml")
    fp0, mvd0 = study.run_ids()[:2]
    snap = new_state(study, None)
    slices = [{"start": "2026-01-01T00:00:00+00:00", "end": "2026-01-01T05:00:00+00:00"}]
    for rid, method in ((fp0, "single:first_person"), (mvd0, "mvd")):
        snap.runs[rid] = RunRecord(
            rid, method, 0, steps=12_000, code_version="a", slices=list(slices)
        )
    snap.slices = list(slices)
    state = new_state(study, StudyState.from_dict(snap.to_dict()), {mvd0: (11_500, "a")})
    mvd = state.runs[mvd0]
    assert (mvd.steps, mvd.code_version, len(mvd.slices), mvd.lost) == (11_500, "a", 1, [])
    assert mvd.carried[0]["steps"] == 12_000 and mvd.carried[0]["carried"] == 11_500
    fp = state.runs[fp0]  # no carry: started over, as before carries
    assert (fp.steps, fp.code_version, fp.carried) == (0, None, [])
    assert fp.lost[0]["steps"] == 12_000
    what = state.events[-1]["what"]
    assert f"resumed from their carry: {mvd0} (12,000 -> 11,500 steps)" in what
    # the record round-trips (study.json)
    again = StudyState.from_dict(json.loads(json.dumps(state.to_dict())))
    assert again.runs[mvd0].carried == mvd.carried
