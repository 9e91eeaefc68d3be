"""`mvd-cluster study report`: write `results/<name>/` from a study's state.

The design in full: docs/design/experiments.study_report.md.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from experiments.records import RunRecord, now_iso, seconds_between
from experiments.study import Study, entries, project
from experiments.study_carry import (
    MAX_PROGRESS_ROWS,
    carry_line,
    drop_carry,
    thin_csv,
    write_carry,
)
from experiments.study_claims import FAILS, SUCCEEDS, TableRow, check_claims, claims_markdown
from experiments.study_pace import MeasuredPaces, measured_paces, pace_of, where_measured
from experiments.study_saliency import SaliencyRecord, saliency_markdown, update_saliency
from experiments.study_state import (
    STATE_FILE,
    StudyState,
    has_checkpoint,
    last_row,
    load_state,
    slice_running,
    sync_runs,
    update_statuses,
)
from mvd.analysis.learning import (
    QUANTITIES,
    Series,
    draw_learning,
    first_and_latest,
    learning_series,
)
from mvd.analysis.learning import save as save_learning
from mvd.analysis.plot import (
    FigureData,
    aggregate,
    collect,
    draw,
    load_run,
    pretty_camera_set,
    save_figure,
)
from mvd.config import PRESETS, ConfigError
from mvd.envs.specs import task_spec
from mvd.runlog import EPISODE_COLUMNS, EVAL_COLUMNS, CsvLog, finite_value, write_json

FIGURE = "success.png"
RETURN_FIGURE = "return.png"
LEARNING_FIGURE = "learning.png"
HISTORY = "HISTORY.md"
"""A study's history written by hand (restarts, machine changes), kept in results/<name>/ and
copied into its README by every report."""
LEARNING_BINS_PER_EVAL = 5
"""learning.png averages progress.csv rows over bins of eval_every / this many env steps."""
TRAINING_COLUMN = "training episodes"
"""The return figure's panel of the actors' own episodes (not an evaluation camera set)."""
TRAINING_WINDOW = 20
"""Training episodes averaged at each end of a run's episodes.csv in the README."""


@dataclass(frozen=True)
class TrainingWindow:
    """`episodes` consecutive training episodes of one run: their env-step range (as the
    learner ingested them), mean return and final-step success rate."""

    episodes: int
    first_step: int
    last_step: int
    mean_return: float
    success_rate: float


def training_episodes(episodes_csv: Path) -> list[tuple[int, float, float]]:
    """(env steps, return, final-step success) of each training episode in a run's
    episodes.csv, in file order; a half-written or foreign row is skipped."""
    out = []
    for r in CsvLog(episodes_csv, EPISODE_COLUMNS).read():
        try:
            out.append((int(float(r["env_steps"])), float(r["return"]), float(r["success"])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def repeated_episodes(episodes_csv: Path) -> tuple[int, int]:
    """(training episodes, those whose (actor, episode id) came before: an actor that replays
    its episodes). Every episode of a run is new since actors of a resumed run take the next
    incarnation; the study's first attempt repeated most of them (results/*-first-attempt)."""
    seen: set[tuple[str, str]] = set()
    n = again = 0
    for r in CsvLog(episodes_csv, EPISODE_COLUMNS).read():
        n += 1
        key = (r.get("actor") or "", r.get("episode_id") or "")
        if key[1]:
            again += key in seen
            seen.add(key)
    return n, again


def return_data(run_dirs: Sequence[Path]) -> FigureData:
    """The return figure's curves: the evaluations' mean return per camera set (as the success
    figure's), and per method a `TRAINING_COLUMN` curve of the training episodes' returns,
    binned to the run's evaluation interval, mean ± std over seeds."""
    data = collect(run_dirs, metric="return")
    points: dict[tuple[str, str, str], dict[int, list[tuple[int, float]]]] = {}
    widths: dict[tuple[str, str, str], int] = {}
    for d in run_dirs:
        run = load_run(d)
        episodes = [(step, ret) for step, ret, _ in training_episodes(d / "episodes.csv")]
        if episodes:
            key = (run.task, TRAINING_COLUMN, run.label)
            points.setdefault(key, {})[run.cfg.seed] = episodes
            widths[key] = max(widths.get(key, 1), run.cfg.evaluator.eval_every)
    curves = dict(data.curves)
    curves |= {k: aggregate(v, widths[k]) for k, v in points.items()}
    return FigureData("return", curves, notes=data.notes)


def learning_data(run_dirs: Sequence[Path]) -> dict[str, dict[str, Series]]:
    """run id (folder name) -> its binned learner numbers (bins of a fifth of the run's
    evaluation interval); runs without a logged update are left out."""
    out = {}
    for d in run_dirs:
        width = max(1, load_run(d).cfg.evaluator.eval_every // LEARNING_BINS_PER_EVAL)
        if series := learning_series(d / "progress.csv", width):
            out[d.name] = series
    return out


def training_windows(
    episodes_csv: Path, window: int = TRAINING_WINDOW
) -> tuple[TrainingWindow, TrainingWindow] | None:
    """(the first `window` training episodes, the latest `window`) of a run's episodes.csv
    (the actors' own episodes, exploration noise on); None without a readable episode."""
    rows = training_episodes(episodes_csv)
    if not rows:
        return None

    def of(part: list[tuple[int, float, float]]) -> TrainingWindow:
        n = len(part)
        return TrainingWindow(
            n, part[0][0], part[-1][0], sum(r[1] for r in part) / n, sum(r[2] for r in part) / n
        )

    return of(rows[:window]), of(rows[-window:])


@dataclass(frozen=True)
class Report:
    folder: Path
    figure: Path | None
    rows: list[TableRow]
    source: str
    claims: list[str]
    """The claims table's Markdown lines."""
    progress: list[str] = field(default_factory=list)
    """Where the study stands: each run's steps, latest evaluation and projected end."""
    carries: list[str] = field(default_factory=list)
    """What happened to the runs' carries (results/<study>/carry/): a line each."""
    saliency: list[SaliencyRecord] = field(default_factory=list)
    """The MVD runs' representation analyses (results/<study>/saliency/)."""


def claims_markers(study: Study) -> tuple[str, str]:
    """The lines between which `study report --readme FILE` writes the claims table."""
    return f"<!-- study claims: {study.name} -->", f"<!-- end of study claims: {study.name} -->"


def claims_span(text: str, study: Study) -> tuple[int, int]:
    """The line numbers of `claims_markers(study)` in `text`; a ConfigError that names the
    markers when they are not there once each, in order."""
    start, end = claims_markers(study)
    lines = text.splitlines()
    if lines.count(start) != 1 or lines.count(end) != 1 or lines.index(start) > lines.index(end):
        raise ConfigError(
            f"it has no place for the claims table: allowed a file with the line {start!r} "
            f"and, below it, the line {end!r}, once each, where the table goes"
        )
    return lines.index(start), lines.index(end)


def replace_claims(text: str, study: Study, table: Sequence[str]) -> str:
    """`text` with the lines between `claims_markers(study)` replaced by `table`
    (`claims_span`'s ConfigError when they are missing)."""
    i, j = claims_span(text, study)
    lines = text.splitlines()
    return "\n".join([*lines[: i + 1], *table, *lines[j:]]) + "\n"


def success_table(data: FigureData, task: str) -> list[TableRow]:
    """One row per method: the values at the last step that all of its runs reached."""
    rows = []
    for label in data.methods(task):
        cols = [c for c in data.columns(task) if (task, c, label) in data.curves]
        curves = [data.curves[(task, c, label)] for c in cols]
        seeds = tuple(sorted({s for c in curves for s in c.seeds}))
        common: set[int] | None = None
        for c in curves:
            full = {int(s) for s, n in zip(c.steps, c.n_seeds, strict=True) if n == len(seeds)}
            common = full if common is None else common & full
        step = max(common) if common else None
        values = {}
        if step is not None:
            for col, c in zip(cols, curves, strict=True):
                k = list(c.steps).index(step)
                values[col] = (float(c.mean[k]), float(c.std[k]))
        rows.append(TableRow(label, seeds, step, values))
    return rows


EARLIER = "earlier"
"""results/<study>/earlier/<run>-<k>/: the copies of a run's earlier attempts, the k-th."""


def _first_row(path: Path) -> str | None:
    """The first data row of a CSV (a run's start: its time), None without one."""
    try:
        with path.open() as f:
            f.readline()
            return f.readline().strip() or None
    except OSError:
        return None


def _keep_earlier(copy: Path, out: Path) -> Path:
    """Move a run's copy in results/ to earlier/<run>-<k>/ (k: the next free number)."""
    k = 1
    while (out / EARLIER / f"{copy.name}-{k}").exists():
        k += 1
    dest = out / EARLIER / f"{copy.name}-{k}"
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(copy, dest)
    return dest


def _copy_runs(study: Study, state: StudyState | None, state_dir: Path, out: Path) -> list[str]:
    """Copy the run folders' files. A copy of an earlier attempt of a run (started over:
    --restart, a lost state; its progress.csv starts elsewhere than the run folder's, or, with
    a `state` (the state directory exists), the run is unfinished and has no folder) moves to
    earlier/ rather than being overwritten; the copies of finished runs whose folder is gone
    are kept."""
    thinned = []
    for rid in study.run_ids():
        src = state_dir / "runs" / rid
        dest = out / "runs" / rid
        if not (src / "config.json").is_file():
            if state is not None and state.runs[rid].finished_at == 0 and dest.is_dir():
                _keep_earlier(dest, out)
            continue
        old = _first_row(dest / "progress.csv")
        if old is not None and old != _first_row(src / "progress.csv"):
            _keep_earlier(dest, out)
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "eval.csv", "episodes.csv"):
            if (src / name).is_file():
                (dest / name).write_bytes((src / name).read_bytes())
        if (src / "progress.csv").is_file() and thin_csv(
            src / "progress.csv", dest / "progress.csv"
        ):
            thinned.append(rid)
    return thinned


def _carries(study: Study, state: StudyState, state_dir: Path, out: Path) -> list[str]:
    """Write the carry of each unfinished run that has trained `carry_every` env steps past its
    last one; drop the carries of finished runs (experiments/study_carry.py)."""
    if not study.carry_every:
        return []
    lines = []
    for rid in study.run_ids():
        rec = state.runs[rid]
        if rec.finished_at > 0:
            if drop_carry(out, rid):
                lines.append(f"{rid}: finished, its carry removed")
            continue
        folder = state_dir / "runs" / rid
        if rec.code_version is None or not has_checkpoint(folder):
            continue
        carry = write_carry(folder, out, rec.code_version, study.carry_every)
        if carry is not None:
            lines.append(carry_line(carry))
    return lines


def write_report(
    study: Study,
    *,
    state_dir: Path,
    results_dir: Path,
    saliency: bool = False,
    say: Callable[[str], None] = print,
) -> Report:
    """`saliency`: analyse the MVD runs whose newest weights are newer than their analysis
    (experiments/study_saliency.py); without it the stored analyses are shown as they are."""
    state_dir = state_dir.expanduser()
    state = own = load_state(state_dir)
    source = f"the state in {state_dir}"
    if state is None:
        state = load_state(results_dir)
        source = f"{results_dir / STATE_FILE} (no state directory {state_dir})"
    if state is None:
        state = StudyState(name=study.name, study_file=str(study.path))
        source = "nothing yet (no state directory, no earlier report)"
    sync_runs(state, study)
    # a slice running now (the report takes no lock): its runs stay "running"
    live = own is not None and slice_running(state_dir)
    running = {r for r, rec in state.runs.items() if rec.status == "running"} if live else set()
    update_statuses(state, study, running, set())
    results_dir.mkdir(parents=True, exist_ok=True)
    thinned = _copy_runs(study, own and state, state_dir, results_dir)
    carries = _carries(study, state, state_dir, results_dir) if own is not None else []
    dirs = [results_dir / "runs" / r for r in study.run_ids()]
    data = collect([d for d in dirs if (d / "config.json").is_file()])
    task = PRESETS[study.preset]["env"]["task"]
    figure = None
    if data.curves:
        title = (study.title or study.name) + ": success vs env steps (mean ± std over seeds)"
        figure = save_figure(draw(data, title=title), results_dir / FIGURE)[0]
    returns = return_data([d for d in dirs if (d / "config.json").is_file()])
    if returns.curves:
        title = (study.title or study.name) + ": mean return vs env steps (mean ± std over seeds)"
        save_figure(draw(returns, title=title), results_dir / RETURN_FIGURE)
    learning = learning_data([d for d in dirs if (d / "config.json").is_file()])
    if learning:
        title = (study.title or study.name) + ": the learner's numbers vs env steps"
        target = -float(task_spec(task).action_dim)
        save_learning(
            draw_learning(learning, title=title, target_entropy=dict.fromkeys(learning, target)),
            results_dir / LEARNING_FIGURE,
        )
    rows = success_table(data, task)
    analyses = update_saliency(study, state, state_dir, results_dir, compute=saliency, say=say)
    claims = claims_table(study, state, rows, extension_rows(study, state, results_dir / "runs"))
    write_json(results_dir / STATE_FILE, state.to_dict())
    paces = measured_paces(study, state, state_dir, results_dir)
    progress = progress_markdown(study, state, results_dir / "runs", paces)
    text = readme(
        study,
        state,
        rows,
        data,
        claims=claims,
        figure=figure,
        source=source,
        thinned=thinned,
        results_dir=results_dir,
        learning=learning,
        runs_dir=state_dir / "runs" if own else None,
        progress=progress,
        saliency=analyses,
    )
    (results_dir / "README.md").write_text(text)
    return Report(results_dir, figure, rows, source, claims, progress, carries, analyses)


@dataclass(frozen=True)
class DemoCandidate:
    """A run's best evaluation for issue 30's demo rule: its worst camera set at that step."""

    run_id: str
    method: str
    env_step: int
    worst_set: str
    success: float
    sets: int


def demo_candidates(study: Study, runs: Path) -> list[DemoCandidate]:
    """Per run with evaluations under `runs/<run_id>/eval.csv` (no camera failing): the
    evaluation whose worst camera set is best, over the steps where every camera set the run
    evaluates has a row (an MVD run: all cameras and each alone; a single-camera run: its
    camera). MVD runs first, then the others in study order."""
    out = []
    for e in entries(study):
        path = runs / e.run_id / "eval.csv"
        if e.extension or not path.is_file():
            continue
        by_step: dict[int, dict[str, list[float]]] = {}
        for r in CsvLog(path, EVAL_COLUMNS).read():
            step, value = finite_value(r, "env_step"), finite_value(r, "success_rate")
            if r.get("fail_schedule") or step is None or value is None:
                continue
            by_step.setdefault(int(step), {}).setdefault(r["camera_set"], []).append(value)
        sets = set().union(*(v.keys() for v in by_step.values())) if by_step else set()
        best: DemoCandidate | None = None
        for step, values in sorted(by_step.items()):
            if set(values) != sets:
                continue
            means = {k: sum(v) / len(v) for k, v in values.items()}
            worst = min(means, key=lambda k: means[k])
            if best is None or means[worst] > best.success:
                best = DemoCandidate(e.run_id, e.method, step, worst, means[worst], len(sets))
        if best is not None:
            out.append(best)
    return sorted(out, key=lambda c: c.method != "mvd")


def _demo_markdown(candidates: Sequence[DemoCandidate], runs: Path | None) -> list[str]:
    """The demo section; `runs`: where the run folders (their checkpoints) are, if here."""
    lines = [
        "## Demo policy",
        "",
        f"Issue 30 ships a policy once one reaches {SUCCEEDS} final-step success on every "
        "camera set it is evaluated on at one evaluation: an MVD run (all cameras and each "
        "alone), until then a single-camera run on its camera. Each run's best evaluation:",
        "",
    ]
    if not candidates:
        return [*lines, "No evaluations yet.", ""]
    lines += [
        "| run | env step | camera sets | worst set | its success | meets the bar |",
        "|---|---|---|---|---|---|",
    ]
    for c in candidates:
        meets = "yes" if c.success >= SUCCEEDS else "no"
        lines.append(
            f"| {c.run_id} | {c.env_step:,} | {c.sets} | {c.worst_set} | {c.success:.2f} | "
            f"{meets} |"
        )
    ready = [c for c in candidates if c.success >= SUCCEEDS]
    mvd = [c for c in ready if c.method == "mvd"]
    pick = mvd[0] if mvd else ready[0] if ready else None
    lines.append("")
    if pick is None:
        lines.append("None meets the bar yet.")
    elif runs is None:
        lines.append(f"Ship {pick.run_id}: its checkpoints are on the machine that ran it.")
    else:
        lines.append(
            f"Ship {pick.run_id}: `mvd-cluster export {runs / pick.run_id} --out "
            f"demo/{pick.run_id}` (the run's best all-camera policy; check its model card's "
            "table), then point `make demo` at it."
        )
    return [*lines, ""]


# -- README ---------------------------------------------------------------------------------


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def _study_path(study: Study) -> str:
    p = study.path.resolve()
    root = p.parent.parent if p.parent.name == "studies" else p.parent
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


def table_markdown(rows: Sequence[TableRow], columns: Sequence[str]) -> list[str]:
    head = ["method", "seeds", "env steps", *(pretty_camera_set(c) for c in columns)]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r.label,
            ", ".join(map(str, r.seeds)),
            "-" if r.step is None else f"{r.step:,}",
            *(
                f"{r.values[c][0]:.2f} ± {r.values[c][1]:.2f}" if c in r.values else "-"
                for c in columns
            ),
        ]
        out.append("| " + " | ".join(cells) + " |")
    return out


PACE_WINDOW_S = 3600.0
"""The pace of a run is measured over the latest hour of its progress.csv in which it trained."""


def last_evaluation(eval_csv: Path) -> str:
    """'7,500: all cameras 0.05; first-person 0.00; ...': the success on each camera set at a
    run's latest evaluation (no camera failing), 'none' without one."""
    rows = CsvLog(eval_csv, EVAL_COLUMNS).read() if eval_csv.is_file() else []
    evals = [
        r
        for r in rows
        if not r.get("fail_schedule")
        and finite_value(r, "env_step") is not None
        and finite_value(r, "success_rate") is not None
    ]
    last = max((int(float(r["env_step"])) for r in evals), default=None)
    if last is None:
        return "none"
    at = sorted(
        (r for r in evals if int(float(r["env_step"])) == last),
        key=lambda r: (r["camera_set"] != "all", r["camera_set"]),
    )
    return f"{last:,}: " + "; ".join(
        f"{pretty_camera_set(r['camera_set'])} {float(r['success_rate']):.2f}" for r in at
    )


def progress_markdown(
    study: Study, state: StudyState, runs: Path, paces: MeasuredPaces
) -> list[str]:
    """Where the study stands: a row per run (not held) with its env steps, its latest
    evaluation (`runs/<run>/eval.csv`) and its end projected at the paces the runs went here
    (`project`, in hours of this machine from the state now), and the projected total."""
    pr = project(study, state.views(), state.extend, pace_of(study, paces))
    ends = {r.entry.run_id: r.end_s for r in pr.runs}
    rows = []
    for rid in study.run_ids():
        rec = state.runs[rid]
        if rec.status == "held":
            continue
        done = rec.status == "done"
        end = "done" if done else "-" if rid not in ends else f"{ends[rid] / 3600:,.1f} h"
        steps = f"{rec.steps:,} ({rec.target:,})"
        latest = last_evaluation(runs / rid / "eval.csv")
        rows.append(f"| {rid} | {rec.status} | {steps} | {latest} | {end} |")
    if pr.unknown:
        total = (
            f"no projection past {', '.join(e.run_id for e in pr.unknown)}: no run like it has "
            "trained here for 30 min yet"
        )
    else:
        total = f"the last run is projected to end in {pr.end_s / 3600:,.1f} h of this machine"
    assumed = ", the undecided extension taken as on" if pr.assumed_extension else ""
    where = where_measured(study, paces, [r.entry for r in pr.runs])
    return [
        f"Where it stands ({now_iso()[:16].replace('T', ' ')} UTC): {total}, at the env steps per "
        f"second its runs went {where} (their training, pauses left out){assumed}"
        + ("; backfilling the core a solo run leaves idle." if study.backfill else "."),
        "",
        "| run | status | env steps (target) | latest evaluation (env step: success) "
        "| projected end |",
        "|---|---|---|---|---|",
        *rows,
    ]


def _earlier_markdown(results_dir: Path) -> list[str]:
    """A row per earlier attempt kept under earlier/: how far it got, its last evaluation."""
    folders = sorted(
        (d for d in (results_dir / EARLIER).glob("*-*") if d.is_dir()),
        key=lambda d: (d.name.rsplit("-", 1)[0], int(d.name.rsplit("-", 1)[1] or 0)),
    )
    if not folders:
        return []
    lines = [
        "## Earlier attempts",
        "",
        f"Runs started over (a lost state directory, `--restart`): their copies, kept in "
        f"`{EARLIER}/`, out of the tables and figures above.",
        "",
        "| run | attempt | env steps reached | last evaluation (env step: success) |",
        "|---|---|---|---|",
    ]
    for d in folders:
        row = last_row(d / "progress.csv")
        steps = int(float(row["env_steps"])) if row and row.get("env_steps") else 0
        shown = last_evaluation(d / "eval.csv")
        run, attempt = d.name.rsplit("-", 1)
        lines.append(f"| {run} | {attempt} | {steps:,} | {shown} |")
    return [*lines, ""]


def _pace(rec: RunRecord, progress: Path | None) -> str:
    """Env steps per hour over the run's latest hour of training (progress.csv rows with updates,
    within one slice: no gap over half an hour), and the hours its target is away at that pace
    (the CPU under a slice sets it: BENCHMARKS.md, study pace)."""
    if rec.finished_at >= rec.target > 0 or progress is None or not progress.is_file():
        return "-"
    try:
        rows = [
            (float(r["time"]), float(r["env_steps"]))
            for r in CsvLog(progress, ["time", "env_steps", "updates"]).read()
            if float(r.get("updates") or 0) > 0
        ]
    except (OSError, ValueError, KeyError):
        return "-"
    if len(rows) < 2:
        return "-"
    t1, s1 = rows[-1]
    i = len(rows) - 1
    while i > 0 and rows[i][0] - rows[i - 1][0] < 1800 and t1 - rows[i - 1][0] <= PACE_WINDOW_S:
        i -= 1
    t0, s0 = rows[i]
    if t1 - t0 < 300 or s1 <= s0:
        return "-"
    per_h = (s1 - s0) / (t1 - t0) * 3600
    left = max(rec.target - rec.steps, 0) / per_h
    return f"{per_h:,.0f} steps/h, ~{left:,.0f} h to go" if left >= 1 else f"{per_h:,.0f} steps/h"


def _runs_markdown(study: Study, state: StudyState, results_dir: Path | None) -> list[str]:
    head = [
        "run",
        "status",
        "env steps (target)",
        "wall time",
        "slices",
        "commits",
        "code version",
        "precision",
        "pace (latest hour)",
        "notes",
    ]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rid in study.run_ids():
        rec = state.runs[rid]
        commits: dict[str, bool] = {}
        for s in rec.slices:
            c = str(s.get("commit", "unknown"))[:10]
            commits[c] = commits.get(c, False) or bool(s.get("dirty"))
        versions = sorted({str(s.get("code_version")) for s in rec.slices})
        # slices before the precision was recorded ran bf16 (the default then, on an AMX CPU)
        precisions = list(dict.fromkeys(str(s.get("precision", "bfloat16")) for s in rec.slices))
        notes = []
        if rec.method in study.held:
            notes.append(f"held: {study.held[rec.method]}")
        notes += [
            f"lost {x['steps']:,} steps with the state dir ({x['time'][:10]}); started "
            "over from zero"
            for x in rec.lost
        ]
        notes += [
            f"state dir lost at {x['steps']:,} steps ({x['time'][:10]}); went on from its carry "
            f"at {x['carried']:,} (replay, target lag and Adam moments started over)"
            for x in rec.carried
        ]
        notes += [
            f"restarted at {x['steps']:,} steps ({x['why']}, {x['time'][:10]})"
            for x in rec.restarts
        ]
        pace = _pace(rec, results_dir and results_dir / "runs" / rid / "progress.csv")
        cells = [
            rid,
            rec.status,
            f"{rec.steps:,} ({rec.target:,})",
            _duration(rec.wall_s),
            str(len(rec.slices)),
            ", ".join(f"{c}{' (dirty)' if d else ''}" for c, d in commits.items()) or "-",
            ", ".join(versions) or "-",
            ", ".join(precisions) or "-",
            pace,
            "; ".join(notes),
        ]
        out.append("| " + " | ".join(cells) + " |")
    return out


def _training_markdown(study: Study, results_dir: Path) -> list[str]:
    found = {
        rid: windows
        for rid in study.run_ids()
        if (windows := training_windows(results_dir / "runs" / rid / "episodes.csv")) is not None
    }
    if not found:
        return []
    out = [
        "## Training episodes",
        "",
        f"The actors' own episodes (stochastic actions, as trained on): the first "
        f"{TRAINING_WINDOW} in episodes.csv and the latest {TRAINING_WINDOW}, with the env steps "
        "they span, their mean return and final-step success rate: a run's returns can rise "
        "long before its deterministic evaluation succeeds at the final step. Repeated: "
        "episodes whose (actor, episode id) came before (an actor replaying its goals; 0 "
        "expected).",
        "",
        "| run | first episodes: env steps | return | success | latest: env steps | return "
        "| success | episodes (repeated) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rid, (first, last) in found.items():
        cells = [rid]
        for part in (first, last):
            cells += [
                f"{part.first_step:,}-{part.last_step:,} ({part.episodes})",
                f"{part.mean_return:.2f}",
                f"{part.success_rate:.2f}",
            ]
        n, again = repeated_episodes(results_dir / "runs" / rid / "episodes.csv")
        cells.append(f"{n:,} ({again:,})")
        out.append("| " + " | ".join(cells) + " |")
    return [*out, ""]


def _learning_markdown(learning: Mapping[str, Mapping[str, Series]], task: str) -> list[str]:
    if not learning:
        return []
    shown = [q for q in QUANTITIES if any(q in s for s in learning.values())]
    out = [
        "## The learner's numbers",
        "",
        f"![the learner's numbers vs env steps]({LEARNING_FIGURE})",
        "",
        "From each run's progress.csv (one update's values every `learner.log_every` updates), "
        "averaged over bins of a fifth of the evaluation interval: the first bin with an update "
        f"-> the latest bin. The entropy's target is {-task_spec(task).action_dim} (-|A|, "
        "dashed in the figure); an InfoNCE term at chance is log(candidates).",
        "",
        "| run | env steps | " + " | ".join(QUANTITIES[q] for q in shown) + " |",
        "|---|---|" + "---|" * len(shown),
    ]
    for rid, series in learning.items():
        ends = first_and_latest(series)
        any_q = next(iter(series.values()))
        cells = [rid, f"{int(any_q.steps[0]):,} -> {int(any_q.steps[-1]):,}"]
        cells += [f"{_num(ends[q][0])} -> {_num(ends[q][1])}" if q in ends else "-" for q in shown]
        out.append("| " + " | ".join(cells) + " |")
    return [*out, ""]


def _num(v: float) -> str:
    return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"


def _extending(study: Study, state: StudyState, seed: int | None = None) -> dict[str, int]:
    """Method -> the extension's step target, for each method with a run still being extended
    (of `seed`; None: of any seed). A later seed's (`then_seeds`) counts once it has started:
    until then the method's verdict is its other runs', as for any method whose next seed is
    still to come."""
    ext = study.extend
    return {
        e.method: e.steps
        for e in entries(study)
        if e.extension
        and ext is not None
        and state.extend
        and seed in (None, e.seed)
        and (e.seed == ext.seed or state.runs[e.run_id].steps > 0)
        and state.runs[e.run_id].finished_at < e.steps
    }


def extension_rows(study: Study, state: StudyState, runs: Path) -> list[TableRow]:
    """The success table of the extended runs of the deciding seed alone, once the study
    decided to extend; `runs`: the folder holding the run folders."""
    ext = study.extend
    if ext is None or not state.extend:
        return []
    dirs = [runs / e.run_id for e in entries(study) if e.extension and e.seed == ext.seed]
    data = collect([d for d in dirs if (d / "config.json").is_file()])
    return success_table(data, PRESETS[study.preset]["env"]["task"])


def claims_table(
    study: Study, state: StudyState, rows: Sequence[TableRow], extended: Sequence[TableRow] = ()
) -> list[str]:
    """The paper's claims as a Markdown table (the report's and, with `--readme`, the README's).

    A claim is judged at the last step all of the method's runs reached, so once another seed's
    run of an extended method has evaluations, its row is at that run's steps (the study's
    target at most). The extended run's own claim follows it (`extended`: `extension_rows`),
    judged at the extension's target: what the extension measured stays in the table, until
    the method's row itself is at that target (`then_seeds` extended too)."""
    task = PRESETS[study.preset]["env"]["task"]
    extending = _extending(study, state)
    claims = check_claims(rows, task, study.steps, study.methods, extending)
    ext = study.extend
    if ext is not None:
        own = {r.label: r for r in rows}
        apart = [
            r
            for r in extended
            if r.label in own
            and own[r.label].seeds != r.seeds
            and (own[r.label].step or 0) < ext.steps
        ]
        labels = {r.label for r in apart}
        longer = [
            replace(c, text=f"{c.text} (seed {ext.seed}, extended to {ext.steps:,})")
            for c in check_claims(apart, task, ext.steps, (), _extending(study, state, ext.seed))
            if c.method in labels
        ]
        claims = [x for c in claims for x in (c, *(e for e in longer if e.method == c.method))]
    return claims_markdown(claims)


def readme(
    study: Study,
    state: StudyState,
    rows: Sequence[TableRow],
    data: FigureData,
    *,
    claims: Sequence[str],
    figure: Path | None,
    source: str,
    thinned: Sequence[str] = (),
    results_dir: Path | None = None,
    learning: Mapping[str, Mapping[str, Series]] | None = None,
    runs_dir: Path | None = None,
    progress: Sequence[str] = (),
    saliency: Sequence[SaliencyRecord] = (),
) -> str:
    task = PRESETS[study.preset]["env"]["task"]
    columns = data.columns(task) if data.curves else []
    ext = study.extend
    lines = [f"# {study.title or study.name}", ""]
    if study.note:
        lines += [study.note, ""]
    extension = (
        f" ({', '.join(ext.methods)} seed {ext.seed}"
        + "".join(f" and then seed {s}" for s in ext.then_seeds)
        + f": {ext.steps:,} if none of "
        f"{', '.join(ext.inputs)} reached {ext.below} success on its own cameras)"
        if ext
        else ""
    )
    lines += [
        f"Study file `{_study_path(study)}`: preset {study.preset}, methods "
        f"{', '.join(study.methods)}; seeds {', '.join(map(str, study.seeds))}; "
        f"{study.steps:,} env steps per run{extension}; {study.parallel} run(s) at a time, "
        f"{study.learner_threads} learner thread(s)"
        + (
            f"; {', '.join(study.solo)} alone, on {study.threads_of(study.solo[0])} threads."
            if study.solo
            else "."
        ),
        "",
        f"Written by `mvd-cluster study report` on {now_iso()} from {source}.",
        "",
    ]
    extending = _extending(study, state)
    lines += [
        "## The paper's claims",
        "",
        f"Each claim on the final-step success of the deterministic evaluations at the last step "
        f"all of the method's runs reached: 'succeeds' is a mean >= {SUCCEEDS}, 'fails' <= "
        f"{FAILS}; a verdict once the runs reached {study.steps:,} env steps, 'not yet' before "
        "and while a method's run is extended"
        + "".join(f"; {m} to {n:,}" for m, n in extending.items())
        + "."
        + (
            f" Once another seed of an extended method has evaluations, the seed {ext.seed} "
            f"run's own claim, judged at {ext.steps:,}, follows the method's"
            + (
                f" until seed {', '.join(map(str, ext.then_seeds))} reached {ext.steps:,} too."
                if ext.then_seeds
                else "."
            )
            if ext is not None
            else ""
        ),
        "",
        *claims,
        "",
    ]
    if progress:
        lines += ["## Where it stands", "", *progress, ""]
    if results_dir is not None:
        lines += _demo_markdown(demo_candidates(study, results_dir / "runs"), runs_dir)
    if figure is not None:
        lines += [f"![success rate vs env steps]({figure.name})", ""]
    if results_dir is not None and (results_dir / RETURN_FIGURE).is_file():
        lines += [
            f"![mean return vs env steps, evaluations and training episodes]({RETURN_FIGURE})",
            "",
        ]
    lines += ["## Success rate", ""]
    if rows:
        lines += [
            "Final-step success rate of the deterministic evaluation episodes, mean ± std over "
            "the seeds done so far, at the last evaluation step that all of a method's runs "
            "reached (evaluations binned to the evaluation interval).",
            "",
            *table_markdown(rows, columns),
            "",
        ]
    else:
        lines += ["No evaluations yet.", ""]
    if results_dir is not None:
        lines += _training_markdown(study, results_dir)
    lines += _learning_markdown(learning or {}, task)
    lines += saliency_markdown(saliency)
    wall = sum(seconds_between(s["start"], s["end"]) for s in state.slices if s.get("end"))
    lines += [f"## Runs ({len(state.slices)} slice(s), {_duration(wall)} in all)", ""]
    lines += [*_runs_markdown(study, state, results_dir), ""]
    if results_dir is not None:
        lines += _earlier_markdown(results_dir)
    if thinned:
        lines += [
            f"progress.csv thinned to at most {MAX_PROGRESS_ROWS} rows: {', '.join(thinned)}.",
            "",
        ]
    if study.held:
        lines += ["## Held methods", ""]
        lines += [f"- {m}: {why}" for m, why in study.held.items()]
        lines.append("")
    if ext is not None:
        lines += ["## Extension rule", ""]
        d = state.extension
        if d is None:
            lines.append("Not decided yet (the seed's input runs have not finished).")
        else:
            shown = ", ".join(
                f"{k} {'no evaluation' if v is None else f'{v:.2f}'}"
                for k, v in d["successes"].items()
            )
            verdict = f"extended to {ext.steps:,} env steps" if d["extend"] else "not extended"
            lines.append(
                f"Decided {d['decided']} ({d['measure']} evaluation on own cameras, below "
                f"{d['below']}): {shown}: {verdict}."
            )
        lines.append("")
    history = results_dir / HISTORY if results_dir is not None else None
    if history is not None and history.is_file():  # written by hand: restarts, machines
        lines += ["## History", "", history.read_text().strip(), ""]
    if state.events:
        lines += ["## Events", ""]
        lines += [f"- {e['time']}: {e['what']}" for e in state.events]
        lines.append("")
    return "\n".join(lines)


__all__ = [
    "FIGURE",
    "LEARNING_FIGURE",
    "RETURN_FIGURE",
    "TRAINING_COLUMN",
    "Report",
    "TableRow",
    "TrainingWindow",
    "learning_data",
    "repeated_episodes",
    "return_data",
    "success_table",
    "thin_csv",
    "training_episodes",
    "training_windows",
    "write_report",
]
