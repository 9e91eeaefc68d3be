"""The paper's claims, one by one, against a study's success table (issue 30).

The design in full: docs/design/experiments.study_claims.md.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from mvd.analysis.plot import pretty_camera_set
from mvd.envs.specs import task_spec


@dataclass(frozen=True)
class TableRow:
    """One method's row of the success table (`study_report.success_table` builds them)."""

    label: str
    seeds: tuple[int, ...]
    step: int | None
    """The last evaluation bin every seed of the method reached in every column (None: none)."""
    values: Mapping[str, tuple[float, float]]
    """column -> (mean, std over seeds) at `step`."""


SUCCEEDS = 0.8
"""A mean success at least this high is "succeeds" (the demo policy's bar too)."""
FAILS = 0.2
"""A mean success at most this high is "fails" ("unable to learn at all", the paper's words)."""
FIRST_PERSON = "first_person"

Verdict = Literal["holds", "does not hold", "not yet", "not in this study"]
Want = Literal["succeeds", "fails"]


@dataclass(frozen=True)
class Claim:
    text: str
    """The claim as the paper makes it."""
    method: str
    """The table row (method label) it is about."""
    checks: tuple[tuple[str, Want], ...]
    """(camera set column, what the claim wants there)."""
    verdict: Verdict
    measured: str
    """The measured success per column, 'first-person 0.85 ± 0.05', or why there is none."""
    step: int | None
    seeds: tuple[int, ...] = ()
    """The seeds `measured` is over (none: no row)."""


def _meets(mean: float, want: Want) -> bool:
    return mean >= SUCCEEDS if want == "succeeds" else mean <= FAILS


def paper_claims(task: str) -> list[tuple[str, str, tuple[tuple[str, Want], ...]]]:
    """(text, method label, checks) of each claim for `task`'s cameras."""
    cams = task_spec(task).cameras
    # The camera claims are about a first-person and third-person cameras (a task without a
    # first-person camera, the smoke task, has only the method claims).
    third = [c for c in cams if c != FIRST_PERSON] if FIRST_PERSON in cams else []
    out: list[tuple[str, str, tuple[tuple[str, Want], ...]]] = []
    if FIRST_PERSON in cams:
        out.append(
            (
                "Single camera: first-person learns",
                f"single:{FIRST_PERSON}",
                ((FIRST_PERSON, "succeeds"),),
            )
        )
    for c in third:
        out.append(
            (
                f"Single camera: {pretty_camera_set(c)} does not learn",
                f"single:{c}",
                ((c, "fails"),),
            )
        )
    out.append(
        (
            "VIB succeeds on all cameras and fails on each single camera",
            "vib",
            (("all", "succeeds"), *((c, "fails") for c in cams)),
        )
    )
    out.append(
        (
            "MVD succeeds on all cameras and on each single camera",
            "mvd",
            (("all", "succeeds"), *((c, "succeeds") for c in cams)),
        )
    )
    return out


def check_claims(
    rows: Sequence[TableRow],
    task: str,
    target_steps: int,
    methods: Sequence[str] = (),
    extending: Mapping[str, int] | None = None,
) -> list[Claim]:
    """Each claim of `paper_claims(task)` against the success table `rows`; a method's runs
    count as finished when their common last evaluation step is at least `target_steps`.
    `methods`: the study's (a method in it with no row yet is "not yet", not "not in").
    `extending`: method -> the steps its extended run is still training to ("not yet")."""
    by_label = {r.label: r for r in rows}
    out = []
    for text, method, checks in paper_claims(task):
        row = by_label.get(method)
        if row is None:
            if method in methods:
                out.append(Claim(text, method, checks, "not yet", "no run yet", None))
            else:
                out.append(Claim(text, method, checks, "not in this study", "-", None))
            continue
        missing = [c for c, _ in checks if c not in row.values]
        if row.step is None or missing:
            what = (
                "no evaluation yet"
                if row.step is None
                else ("not evaluated on " + ", ".join(pretty_camera_set(c) for c in missing))
            )
            out.append(Claim(text, method, checks, "not yet", what, row.step, row.seeds))
            continue
        measured = "; ".join(
            f"{pretty_camera_set(c)} {row.values[c][0]:.2f} ± {row.values[c][1]:.2f}"
            for c, _ in checks
        )
        if row.step < target_steps or method in (extending or {}):
            verdict: Verdict = "not yet"
        elif all(_meets(row.values[c][0], want) for c, want in checks):
            verdict = "holds"
        else:
            verdict = "does not hold"
        out.append(Claim(text, method, checks, verdict, measured, row.step, row.seeds))
    return out


def claims_markdown(claims: Sequence[Claim]) -> list[str]:
    """The claims table: claim, method, seeds, env steps, measured success, verdict."""
    out = [
        "| claim | method | seeds | env steps | success (mean ± std over seeds) | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        s = ", ".join(map(str, c.seeds)) or "-"
        step = "-" if c.step is None else f"{c.step:,}"
        out.append(f"| {c.text} | {c.method} | {s} | {step} | {c.measured} | {c.verdict} |")
    return out


__all__ = ["FAILS", "SUCCEEDS", "Claim", "check_claims", "claims_markdown", "paper_claims"]
