"""`plot`, `sweep`, `envs show` and `study run | report`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from deploy import options as o
from deploy.commands.common import err
from mvd.config import PRESETS, ConfigError
from mvd.suggest import did_you_mean


def plot(
    run_dirs: Annotated[
        list[Path], typer.Argument(help="Run folders to plot (a folder of runs is expanded).")
    ],
    out: Annotated[
        Path, typer.Option(help="Output figure: .png, .svg, or .pdf (a .png is written beside it).")
    ] = Path("fig.png"),
    metric: Annotated[
        str, typer.Option(help="'success' (final-step success rate) or 'return' (mean return).")
    ] = "success",
    by_failure: Annotated[
        bool,
        typer.Option(
            "--by-failure", help="Success vs camera-failure step (eval rows with a fail_schedule)."
        ),
    ] = False,
) -> None:
    """Draw the paper's figure from run folders: success vs env steps per camera set.

    One row per task; columns 'all cameras' | each camera | other camera sets; one line per
    method (mean ± std over seeds, evaluations binned to evaluator.eval_every).
    """
    if metric not in ("success", "return"):
        raise ConfigError(f"--metric={metric!r} is invalid: allowed one of 'success', 'return'")
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise ConfigError(f"--out={str(out)!r} is invalid: allowed a file ending .png, .pdf, .svg")
    for d in run_dirs:
        if not d.is_dir():
            raise ConfigError(f"RUN_DIRS={str(d)!r} is invalid: allowed existing folders")
    from mvd.analysis.plot import plot_runs

    try:
        data, paths = plot_runs(run_dirs, out, metric=metric, by_failure=by_failure)  # type: ignore[arg-type]
    except ValueError as e:
        err.print(f"error: mvd-cluster plot: {e}", markup=False)
        raise typer.Exit(1) from None
    for note in data.notes:
        err.print(f"warning: {note}", markup=False)
    for (task, column, label), c in sorted(data.curves.items()):
        print(
            f"{task} | {column} | {label}: {len(c.seeds)} seed(s), {len(c.steps)} points, "
            f"last {c.mean[-1]:.3g} ± {c.std[-1]:.2g} at {c.steps[-1]}"
        )
    print(f"wrote {', '.join(map(str, paths))}")


def sweep(
    methods: Annotated[
        str,
        typer.Option(
            help="Comma-separated methods: mvd, mvd_shared_only, randomised, vib, "
            "single:<camera>, single:each (one per camera), mvd:reference, mvd:bilinear, "
            "mvd:no_shared_neg, mvd:no_private_neg."
        ),
    ] = "mvd,vib,mvd_shared_only,single:each",
    tasks: Annotated[
        str, typer.Option(help="Comma-separated task presets: " + ", ".join(PRESETS) + ".")
    ] = "panda-reach",
    seeds: Annotated[int, typer.Option(help="Seeds per task and method: 0 .. N-1.")] = 5,
    steps: o.StepsOpt = None,
    parallel: Annotated[int, typer.Option(help="Runs at a time (subprocesses).")] = 1,
    sets: o.SetOpt = None,
    runs_dir: Annotated[str, typer.Option(help="Folder of the run folders.")] = "runs",
    serial: Annotated[
        bool, typer.Option("--serial", help="Each run as `mvd-cluster serial` (default `up`).")
    ] = False,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the runs' commands and exit.")
    ] = False,
) -> None:
    """Run the paper's grid (tasks x methods x seeds), skipping finished runs, then draw
    <runs-dir>/figures/sweep.png and write <runs-dir>/sweeps/sweep-<time>.json (every
    invocation its own; <runs-dir>/sweep.json is the latest)."""
    from experiments.sweep import command, grid, run_sweep, skipped_combinations

    if parallel < 1:
        raise ConfigError(f"--parallel={parallel} is invalid: allowed an integer >= 1")
    task_list = [t.strip() for t in tasks.split(",") if t.strip()]
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    if not task_list:
        raise ConfigError(
            f"--tasks={tasks!r} is invalid{did_you_mean([tasks], PRESETS)}: "
            f"allowed one of {', '.join(PRESETS)}"
        )
    if not method_list:
        raise ConfigError(f"--methods={methods!r} is invalid: allowed a comma-separated list")
    runs = grid(task_list, method_list, seeds, steps=steps, sets=sets or [], runs_dir=runs_dir)
    for combo in skipped_combinations(method_list, task_list):
        err.print(f"note: no run for {combo} (no such camera)", markup=False)
    if dry_run:
        for k, r in enumerate(runs):
            cmd = command(r, serial=serial, slot=k % parallel, parallel=parallel)
            print(f"{r.run_id}: mvd-cluster {' '.join(cmd[3:])}")
        return
    meta = {
        "tasks": task_list,
        "methods": method_list,
        "seeds": seeds,
        "serial": serial,
        "parallel": parallel,
        "steps": steps,
        "sets": sets or [],
    }
    records = run_sweep(runs, runs_dir=runs_dir, serial=serial, parallel=parallel, meta=meta)
    failed = [r.run_id for r in records if r.status == "failed"]
    if failed:
        err.print(f"mvd-cluster sweep: {len(failed)} run(s) failed: {', '.join(failed)}")
        raise typer.Exit(1)


def envs_show(
    tasks: Annotated[list[str], typer.Argument(help="Task names (or 'all').")],
    out: Annotated[Path, typer.Option(help="Output PNG.")] = Path("grid.png"),
    steps: Annotated[int, typer.Option(help="Random steps before the picture.")] = 5,
    image_size: Annotated[int, typer.Option(help="Image side in pixels.")] = 84,
    seed: Annotated[int, typer.Option(help="Env seed.")] = 0,
) -> None:
    """Save a picture of every camera of the given tasks after a few random steps."""
    from mvd.envs.specs import TASKS

    names = list(TASKS) if tasks == ["all"] else tasks
    for t in names:
        if t not in TASKS:
            raise ConfigError(f"TASK={t!r} is invalid: allowed one of {', '.join(TASKS)}, all")
    from mvd.envs.show import save_camera_grid

    save_camera_grid(names, out, steps=steps, seed=seed, image_size=image_size)
    print(f"wrote {out}")


StudyArg = Annotated[
    Path, typer.Argument(help="A study file (studies/*.toml).", show_default=False)
]


StateDirOpt = Annotated[
    Path | None,
    typer.Option(
        help="Run folders, checkpoints and study.json (default "
        "~/.cache/mvd-cluster/studies/<name>/).",
        show_default=False,
    ),
]


ResultsDirOpt = Annotated[
    Path | None,
    typer.Option(
        help="Report folder (default results/<name>/ beside the studies/ folder).",
        show_default=False,
    ),
]


def _study_dirs(study_file: Path, state_dir: Path | None, results_dir: Path | None) -> Any:
    from experiments.study import load_study
    from experiments.study_state import default_results_dir, default_state_dir

    study = load_study(study_file)
    return (
        study,
        state_dir or default_state_dir(study.name),
        results_dir or default_results_dir(study),
    )


StudiesArg = Annotated[
    list[Path],
    typer.Argument(
        help="Study files (studies/*.toml), in order of preference: the first whose "
        "requires.max_run_hours this machine meets is advanced, the others are said and passed "
        "over.",
        show_default=False,
    ),
]


def _pick_study(study_files: list[Path], state_dir: Path | None, results_dir: Path | None) -> Any:
    """The first study (with its dirs) that fits this machine (experiments/study_pace.py), each
    passed-over one said on stderr; ConfigError when none does."""
    from experiments.study_pace import fits_here
    from mvd.golden import code_version

    said = []
    for f in study_files:
        picked = _study_dirs(f, state_dir, results_dir)
        ok, line = fits_here(picked[0], picked[1].expanduser(), code_version())
        if ok:
            if picked[0].max_run_hours is not None:
                print(line + ": it runs")
            return picked
        err.print(line + ": passed over here", markup=False, soft_wrap=True)
        said.append(picked[0].name)
    raise ConfigError(
        f"STUDY={', '.join(said)} is invalid here: no study given fits this machine's pace "
        "(allowed: a study whose [requires] max_run_hours this CPU meets; add a smaller one)"
    )


def study_run(
    study_files: StudiesArg,
    for_: Annotated[
        str | None,
        typer.Option(
            "--for",
            help="Advance for at most this long (150m, 2h, 1h30m, 20s; required): the runs "
            "get SIGINT slice.stop_margin_s before the end and write their final checkpoint.",
            show_default=False,
        ),
    ] = None,
    state_dir: StateDirOpt = None,
    results_dir: ResultsDirOpt = None,
    restart: Annotated[
        list[str] | None,
        typer.Option(
            help="Start this run over from zero (repeatable): needed to go on after a change "
            "of the golden checksums (mvd.golden.code_version()).",
            show_default=False,
        ),
    ] = None,
    why: Annotated[
        str,
        typer.Option(
            help="With --restart: why the runs start over (kept in the study's state; the "
            "report's runs table and events show it).",
        ),
    ] = "",
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the schedule and the next command.")
    ] = False,
    slurm: Annotated[
        bool,
        typer.Option(
            "--slurm",
            help="Run nothing: print an sbatch line of deploy/slurm/mvd-cluster.sbatch per run "
            "not yet finished (deploy/README.md, Slurm).",
        ),
    ] = False,
) -> None:
    """Advance a study: start or resume its runs in order (niced `mvd-cluster up`
    subprocesses) until the time is up; the next call goes on where this one stopped. With
    several study files, the first whose requires.max_run_hours this machine's measured pace
    meets."""
    from experiments.study import parse_duration
    from experiments.study_run import dry_run_lines, run_study_slice

    if len(study_files) > 1 and (restart or state_dir or results_dir):
        raise ConfigError(
            "--restart, --state-dir and --results-dir are invalid with several "
            "study files: allowed with one"
        )
    if dry_run or slurm:
        from experiments.study_run import slurm_lines

        study, state, results = _study_dirs(study_files[0], state_dir, results_dir)
        lines = (slurm_lines if slurm else dry_run_lines)(
            study, state_dir=state, results_dir=results
        )
        print("\n".join(lines))
        return
    if for_ is None:
        raise ConfigError("--for is missing: allowed a duration like 150m, 2h, 1h30m, 20s")
    for_s = parse_duration(for_)
    if why and not restart:
        raise ConfigError("--why is given without --restart: it says why runs start over")
    try:
        study, state, results = _pick_study(study_files, state_dir, results_dir)
        code = run_study_slice(
            study,
            state_dir=state,
            results_dir=results,
            for_s=for_s,
            restart=restart or [],
            why=why,
        )
    except RuntimeError as e:  # another slice holds the state; golden.json unreadable; the
        # pace probe failed
        err.print(f"error: {e}", markup=False)
        raise typer.Exit(1) from None
    raise typer.Exit(code)


def study_report(
    study_file: StudyArg,
    state_dir: StateDirOpt = None,
    results_dir: ResultsDirOpt = None,
    readme: Annotated[
        Path | None,
        typer.Option(
            help="Also write the claims table and where the study stands (each run's steps, "
            "latest evaluation, projected end) into this Markdown file (the project's README), "
            "between the lines '<!-- study claims: NAME -->' and '<!-- end of study claims: "
            "NAME -->'.",
            show_default=False,
        ),
    ] = None,
    saliency: Annotated[
        bool,
        typer.Option(
            "--saliency",
            help="Also map the policy saliency (the paper's appendix) of each MVD run whose "
            "newest checkpoint is newer than its map: ~30 s per run at 32 px on 2 cores, ~4 min "
            "at 84 px. Without it the maps already made are shown.",
        ),
    ] = False,
) -> None:
    """Write results/<name>/: each run's eval.csv and progress.csv, the figure in the paper's
    layout and a README.md with the success table, the runs, commits and code versions."""
    from experiments.study_report import claims_span, replace_claims, write_report
    from experiments.study_saliency import saliency_claim

    study, state, results = _study_dirs(study_file, state_dir, results_dir)
    text = ""
    if readme is not None:  # checked before any work
        if not readme.is_file():
            raise ConfigError(f"--readme={str(readme)!r} is invalid: allowed an existing file")
        text = readme.read_text()
        try:
            claims_span(text, study)
        except ConfigError as e:
            raise ConfigError(f"--readme={str(readme)!r} is invalid: {e}") from None
    report = write_report(study, state_dir=state, results_dir=results, saliency=saliency)
    if readme is not None:
        link = os.path.relpath(results / "README.md", readme.resolve().parent)
        reading = saliency_claim(report.saliency, link)
        extra = [reading, ""] if reading else []
        table = [*report.claims, "", *extra, *report.progress]
        readme.write_text(replace_claims(text, study, table))
        print(f"wrote the claims table and where the study stands into {readme}")
    for r in report.rows:
        cells = ", ".join(f"{c} {m:.2f}±{s:.2f}" for c, (m, s) in r.values.items())
        at = "-" if r.step is None else f"{r.step:,}"
        print(f"{r.label} (seeds {', '.join(map(str, r.seeds))}) at {at}: {cells or '-'}")
    for line in report.carries:
        print(line)
    print(f"wrote {report.folder} (from {report.source})")
