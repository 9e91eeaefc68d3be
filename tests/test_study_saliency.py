"""The study's representation analysis (experiments/study_saliency.py): the saliency maps of a
real smoke MVD checkpoint, kept and reused until newer weights come, read from the carry when
the state directory has none, and the paper's reading on hand-made records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from deploy.serial import run_serial
from experiments.study import load_study
from experiments.study_carry import write_carry
from experiments.study_saliency import (
    SALIENCY_DIR,
    SaliencyRecord,
    newest_weights,
    read_record,
    saliency_claim,
    saliency_markdown,
    update_saliency,
)
from experiments.study_state import new_state
from mvd.config import preset

STUDY = """
preset = "smoke"
steps = 150
seeds = [0]
methods = ["mvd", "single:cam_a"]
"""


def test_each_mvd_run_is_mapped_once_per_checkpoint_and_from_its_carry(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(STUDY)
    study = load_study(tmp_path / "s.toml")
    rid = study.run_id("mvd", 0)
    state_dir, results = tmp_path / "state", tmp_path / "results"
    cfg = preset(
        "smoke",
        runs_dir=str(state_dir / "runs"),
        run_id=rid,
        total_steps=150,
        learner={"init_steps": 50},
        evaluator={"camera_sets": ("none",)},
    )
    run_serial(cfg, show_progress=False)
    state = new_state(study, None)
    state.runs[rid].status, state.runs[rid].target = "done", 150
    said: list[str] = []
    first = update_saliency(study, state, state_dir, results, compute=True, say=said.append)
    assert [r.run_id for r in first] == [rid]  # single:cam_a is not analysed
    r = first[0]
    assert r.env_steps == 150 and r.final and r.checkpoint.startswith("learner-")
    assert set(r.shared) == set(r.private) == {"cam_a", "cam_b"}
    assert all(v > 0 for v in [*r.shared.values(), *r.private.values()])
    assert (results / SALIENCY_DIR / r.figure).stat().st_size > 1000
    assert read_record(results, rid) == r
    # the same weights: kept, not mapped again
    again = update_saliency(study, state, state_dir, results, compute=True, say=said.append)
    assert again == [r] and len(said) == 1, said
    # the state directory lost: the carry's weights are the run's newest
    write_carry(state_dir / "runs" / rid, results, "v", 100)
    shutil.rmtree(state_dir)
    found = newest_weights(state_dir, results, rid)
    assert found is not None and found[:2] == ("carry", 150)
    # a record that does not read is none (mapped again with compute)
    (results / SALIENCY_DIR / f"{rid}.json").write_text("{")
    assert read_record(results, rid) is None
    assert update_saliency(study, state, state_dir, results, compute=False) == []
    redone = update_saliency(study, state, state_dir, results, compute=True, say=said.append)
    assert redone[0].checkpoint == "carry" and redone[0].shared == r.shared
    assert json.loads((results / SALIENCY_DIR / f"{rid}.json").read_text())["checkpoint"] == (
        "carry"
    )


def _record(run: str, shared: float, private: float, *, final: bool) -> SaliencyRecord:
    cams = ("first_person", "third_person_front")
    return SaliencyRecord(
        run_id=run,
        env_steps=60_000,
        checkpoint="learner-1.pt",
        final=final,
        shared=dict.fromkeys(cams, shared),
        private={cams[0]: private, cams[1]: shared / 2},
        figure=f"{run}.png",
    )


def test_the_papers_reading_waits_for_finished_runs_and_names_the_cameras_against_it() -> None:
    link = "results/s/README.md"
    going = _record("mvd-s0", 0.002, 0.02, final=False)
    line = saliency_claim([going], link)
    assert line is not None and "not yet (no MVD run has finished)" in line
    assert "mvd-s0 at 60,000: the private maximum is higher (first-person 10x)" in line
    assert f"]({link})" in line
    against = saliency_claim([_record("mvd-s0", 0.002, 0.02, final=True)], link)
    assert against is not None and "): does not hold;" in against
    holds = saliency_claim([_record("mvd-s0", 0.03, 0.02, final=True), going], link)
    assert holds is not None and "): holds;" in holds  # the unfinished run is not judged
    assert saliency_claim([], link) is None
    table = saliency_markdown([going])
    assert (
        "| mvd-s0 | 60,000 (learner-1.pt) | 0.002 / 0.02 | 0.002 / 0.001 | no (training goes on) |"
        in (table)
    )
    assert f"![mvd-s0 saliency]({SALIENCY_DIR}/mvd-s0.png)" in table
