"""The paper's claims checked against a study's success table (experiments/study_claims.py)."""

from __future__ import annotations

from experiments.study_claims import FAILS, SUCCEEDS, check_claims, claims_markdown
from experiments.study_report import TableRow

CAMS = ("first_person", "third_person_front", "third_person_side")


def row(label: str, step: int | None, **values: float) -> TableRow:
    return TableRow(label, (0, 1), step, {k: (v, 0.1) for k, v in values.items()})


def test_each_claim_gets_its_verdict_from_the_measured_success() -> None:
    rows = [
        row("single:first_person", 30_000, first_person=0.9),  # learns: holds
        row("single:third_person_front", 30_000, third_person_front=0.5),  # neither: not hold
        row("single:third_person_side", 10_000, third_person_side=0.0),  # short of the target
        row("mvd", 30_000, all=0.95, **dict.fromkeys(CAMS, 0.85)),
    ]  # no VIB run
    claims = {c.method: c for c in check_claims(rows, "panda-reach", 30_000)}
    assert claims["single:first_person"].verdict == "holds"
    assert claims["single:third_person_front"].verdict == "does not hold"
    assert claims["single:third_person_side"].verdict == "not yet"
    assert claims["single:third_person_side"].measured == "third-person (side) 0.00 ± 0.10"
    assert claims["vib"].verdict == "not in this study"
    claims = {c.method: c for c in check_claims(rows, "panda-reach", 30_000, ("vib",))}
    assert (claims["vib"].verdict, claims["vib"].measured) == ("not yet", "no run yet")
    mvd = claims["mvd"]
    assert mvd.verdict == "holds" and mvd.step == 30_000
    assert mvd.measured.startswith("all cameras 0.95 ± 0.10; first-person 0.85 ± 0.10")
    # one single camera below the bar is enough for MVD's claim not to hold
    worse = row(
        "mvd",
        30_000,
        all=0.95,
        first_person=0.9,
        third_person_front=0.9,
        third_person_side=SUCCEEDS - 0.01,
    )
    (mvd,) = [c for c in check_claims([worse], "panda-reach", 30_000) if c.method == "mvd"]
    assert mvd.verdict == "does not hold"
    # a method whose run is extended past the budget has no verdict until it gets there
    short = row("single:first_person", 35_000, first_person=0.15)
    extending = {"single:first_person": 60_000}
    (fp,) = [
        c
        for c in check_claims([short], "panda-reach", 30_000, (), extending)
        if c.method == "single:first_person"
    ]
    assert (fp.verdict, fp.measured) == ("not yet", "first-person 0.15 ± 0.10")
    (fp,) = [
        c for c in check_claims([short], "panda-reach", 30_000) if c.method == "single:first_person"
    ]
    assert fp.verdict == "does not hold"


def test_vib_must_fail_on_every_single_camera_and_missing_columns_are_not_yet() -> None:
    vib = row(
        "vib", 30_000, all=0.9, first_person=FAILS, third_person_front=0.1, third_person_side=0.0
    )
    (c,) = [c for c in check_claims([vib], "panda-reach", 30_000) if c.method == "vib"]
    assert c.verdict == "holds"  # FAILS itself counts as failing
    partial = row("vib", 30_000, all=0.9)  # the single-camera evaluators never ran
    (c,) = [c for c in check_claims([partial], "panda-reach", 30_000) if c.method == "vib"]
    assert c.verdict == "not yet" and "not evaluated on first-person" in c.measured
    none = row("vib", None)
    (c,) = [c for c in check_claims([none], "panda-reach", 30_000) if c.method == "vib"]
    assert (c.verdict, c.measured) == ("not yet", "no evaluation yet")
    lines = claims_markdown([c])
    assert lines[2] == (
        "| VIB succeeds on all cameras and fails on each single camera | vib | "
        "0, 1 | - | no evaluation yet | not yet |"
    )


def test_metaworld_has_one_third_person_camera_and_smoke_no_first_person() -> None:
    texts = [c.text for c in check_claims([], "metaworld-soccer", 1)]
    assert texts[:2] == [
        "Single camera: first-person learns",
        "Single camera: third-person does not learn",
    ]
    assert [c.method for c in check_claims([], "smoke", 1)] == ["vib", "mvd"]
