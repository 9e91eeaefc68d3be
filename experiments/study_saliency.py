"""The paper's representation analysis (its appendix, Figure 9) on a study's MVD runs: policy
saliency through the shared and the private representation of each run's newest checkpoint,
kept in results/<study>/saliency/ (`study report --saliency` computes what is new).

The design in full: docs/design/experiments.study_saliency.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from experiments.records import now_iso
from experiments.study import Study, entries
from experiments.study_carry import CHECKPOINT, carry_dir, read_carry
from experiments.study_state import StudyState
from mvd.analysis.plot import pretty_camera_set

SALIENCY_DIR = "saliency"
METHODS = ("mvd",)
"""The methods analysed: the paper's figure is MVD's (shared and private representations)."""
OBSERVATION_SEEDS = (0, 1, 2)
"""Env seeds of the observations mapped (each after 5 seeded random steps, as `mvd-cluster
saliency`); the figure is the first one's, the maxima are means over all."""
OBSERVATION_STEPS = 5


@dataclass(frozen=True)
class SaliencyRecord:
    """One run's analysis: per camera, the mean over the observations of each map's maximum
    (the raw attributions the paper compares across its two scales)."""

    run_id: str
    env_steps: int
    checkpoint: str
    """Where the weights came from: a checkpoint's file name, or 'carry' (the run's carry)."""
    final: bool
    """The run had finished its target when this checkpoint was analysed (the paper's "by the
    end of training")."""
    shared: Mapping[str, float]
    private: Mapping[str, float]
    figure: str
    """The figure's file name in saliency/."""
    seeds: tuple[int, ...] = OBSERVATION_SEEDS
    time: str = ""

    @property
    def shared_higher(self) -> bool:
        """The paper's reading: on every camera the shared maximum is above the private one."""
        return all(self.shared[c] > self.private[c] for c in self.shared)


def _record_path(results_dir: Path, run_id: str) -> Path:
    return results_dir / SALIENCY_DIR / f"{run_id}.json"


def read_record(results_dir: Path, run_id: str) -> SaliencyRecord | None:
    """The stored analysis of `run_id` (None: none, or one that does not read)."""
    try:
        d = json.loads(_record_path(results_dir, run_id).read_text())
        return SaliencyRecord(**{**d, "seeds": tuple(d["seeds"])})
    except (OSError, ValueError, TypeError, KeyError):
        return None


def newest_weights(
    state_dir: Path, results_dir: Path, run_id: str
) -> tuple[str, int, dict[str, Any], Path] | None:
    """(source name, env steps, checkpoint state, folder with its config.json) of the run's
    newest weights: the state directory's newest checkpoint, else the run's carry."""
    import torch

    from mvd.checkpoint import load_latest

    folder = state_dir / "runs" / run_id
    found = load_latest(folder / "checkpoints", log=lambda _: None)
    if found is not None:
        path, state = found
        return path.name, int(state["counters"]["env_steps"]), state, folder
    carry = read_carry(results_dir, run_id)
    src = carry_dir(results_dir, run_id)
    if carry is None or not (src / CHECKPOINT).is_file():
        return None
    state = torch.load(src / CHECKPOINT, map_location="cpu", weights_only=False)
    return "carry", carry.env_steps, state, src


def analyse(
    run_id: str,
    source: str,
    env_steps: int,
    state: Mapping[str, Any],
    config_dir: Path,
    out: Path,
    *,
    final: bool,
    ig_steps: int = 32,
    nt_samples: int = 5,
    seeds: Sequence[int] = OBSERVATION_SEEDS,
) -> SaliencyRecord:
    """Map the checkpoint `state` on each observation (`mvd-cluster saliency`'s weighted maps,
    its defaults) and write its record and the first observation's figure into `out`."""
    from mvd.analysis.saliency import (
        agent_from_state,
        checkpoint_config,
        draw_saliency,
        observe,
        raw_saliency,
    )

    cfg = checkpoint_config(state, config_dir / "config.json")
    if cfg is None:
        raise ValueError(f"{run_id}: no config in its checkpoint or in {config_dir}")
    shared: dict[str, list[float]] = {}
    private: dict[str, list[float]] = {}
    figure = f"{run_id}.png"
    agent = None
    for k, seed in enumerate(seeds):
        obs, spec = observe(cfg, steps=OBSERVATION_STEPS, seed=seed)
        if agent is None:
            agent = agent_from_state(state, cfg, spec)
        raw = raw_saliency(agent, obs, ig_steps=ig_steps, nt_samples=nt_samples, seed=seed)
        for cam, m in raw.items():
            if m.private is None:
                raise ValueError(f"{run_id}: camera {cam} has no private representation")
            shared.setdefault(cam, []).append(float(m.shared.max()))
            private.setdefault(cam, []).append(float(m.private.max()))
        if k == 0:
            title = f"{run_id}: policy saliency at {env_steps:,} env steps ({source})"
            out.mkdir(parents=True, exist_ok=True)
            draw_saliency(obs, raw, title=title).savefig(out / figure, dpi=120)
    record = SaliencyRecord(
        run_id=run_id,
        env_steps=env_steps,
        checkpoint=source,
        final=final,
        shared={c: sum(v) / len(v) for c, v in shared.items()},
        private={c: sum(v) / len(v) for c, v in private.items()},
        figure=figure,
        seeds=tuple(seeds),
        time=now_iso(),
    )
    (out / f"{run_id}.json").write_text(json.dumps(asdict(record), indent=1) + "\n")
    return record


def analysed_runs(study: Study) -> list[str]:
    """The study's runs of `METHODS`, in schedule order."""
    return [e.run_id for e in entries(study) if not e.extension and e.method in METHODS]


def update_saliency(
    study: Study,
    state: StudyState,
    state_dir: Path,
    results_dir: Path,
    *,
    compute: bool,
    say: Callable[[str], None] = print,
) -> list[SaliencyRecord]:
    """Each analysed run's record; with `compute`, a run whose newest weights are at other env
    steps than its record (or that has none) is analysed again first (~30 s per run at 32 px
    on 2 cores, ~4 min at 84 px)."""
    records = []
    for rid in analysed_runs(study):
        old = read_record(results_dir, rid)
        if compute:
            found = newest_weights(state_dir, results_dir, rid)
            if found is not None and (old is None or found[1] != old.env_steps):
                source, steps, ckpt, config_dir = found
                rec = state.runs.get(rid)
                final = rec is not None and rec.status == "done" and steps >= rec.target
                say(f"saliency of {rid} at {steps:,} env steps ({source}) ...")
                old = analyse(
                    rid, source, steps, ckpt, config_dir, results_dir / SALIENCY_DIR, final=final
                )
        if old is not None:
            records.append(old)
    return records


def saliency_markdown(records: Sequence[SaliencyRecord]) -> list[str]:
    """The results README's section: the paper's reading, each run's maxima and figure."""
    if not records:
        return []
    lines = [
        "## Representation analysis (the paper's appendix)",
        "",
        "The paper maps the policy's attention through each representation (Integrated "
        "Gradients + SmoothGrad-Squared; its Figure 9) and reads that by the end of training "
        "the shared representation's attributions are higher than the private one's on every "
        'camera ("the policy focuses more on the shared representation"). Here: '
        "`mvd-cluster saliency`'s weighted maps of each MVD run's newest checkpoint, the "
        f"maxima averaged over {len(records[0].seeds)} observations (env seeds "
        f"{', '.join(map(str, records[0].seeds))}, {OBSERVATION_STEPS} random steps each; "
        "the figure is the first), written by `study report --saliency`.",
        "",
    ]
    cams = list(records[0].shared)
    head = " | ".join(f"{pretty_camera_set(c)}: shared / private max" for c in cams)
    lines += [f"| run | env steps | {head} | shared higher on every camera |"]
    lines += ["|---|---|" + "---|" * len(cams) + "---|"]
    for r in records:
        cells = " | ".join(f"{r.shared[c]:.3g} / {r.private[c]:.3g}" for c in cams)
        reading = "yes" if r.shared_higher else "no"
        if not r.final:
            reading += " (training goes on)"
        lines.append(f"| {r.run_id} | {r.env_steps:,} ({r.checkpoint}) | {cells} | {reading} |")
    lines.append("")
    for r in records:
        lines += [f"![{r.run_id} saliency]({SALIENCY_DIR}/{r.figure})", ""]
    return lines


def saliency_claim(records: Sequence[SaliencyRecord], results: str) -> str | None:
    """One sentence for the project README: the paper's reading against the finished runs
    (`results`: the results README it points to)."""
    if not records:
        return None
    done = [r for r in records if r.final]
    if not done:
        verdict = "not yet (no MVD run has finished)"
    elif all(r.shared_higher for r in done):
        verdict = "holds"
    else:
        verdict = "does not hold"
    return (
        "**Representation analysis** (the paper's appendix: by the end of training the policy's "
        "attributions through the shared representation are higher than through the private "
        f"one on every camera): {verdict}; {'; '.join(_reading(r) for r in records)} "
        f"([{results}]({results}), Representation analysis)."
    )


def _reading(r: SaliencyRecord) -> str:
    if r.shared_higher:
        return f"{r.run_id} at {r.env_steps:,}: shared higher on every camera"
    lower = [c for c in r.shared if r.shared[c] <= r.private[c]]
    ratios = ", ".join(
        f"{pretty_camera_set(c)} {r.private[c] / max(r.shared[c], 1e-12):.0f}x" for c in lower
    )
    return f"{r.run_id} at {r.env_steps:,}: the private maximum is higher ({ratios})"


__all__ = [
    "METHODS",
    "OBSERVATION_SEEDS",
    "SALIENCY_DIR",
    "SaliencyRecord",
    "analyse",
    "analysed_runs",
    "newest_weights",
    "read_record",
    "saliency_claim",
    "saliency_markdown",
    "update_saliency",
]
