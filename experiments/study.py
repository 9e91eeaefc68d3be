"""A learning study: a TOML file in `studies/` and the pure decisions of its schedule (which
run next, to what target, whether the extension is due), tested without processes.

The TOML schema and the rules in full: docs/design/experiments.study.md.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from deploy import options as o
from experiments.launch import METHODS, cameras_of, method_options
from experiments.launch import run_id as launch_run_id
from experiments.launch import up_args as cli_args
from mvd.config import PRESETS, ConfigError, RunConfig
from mvd.runlog import finite_value

Measure = Literal["last", "best"]
Status = Literal["done", "held", "skipped", "waiting", "running", "ready"]
Action = Literal["start", "resume", "restart", "refuse"]

_TOP_KEYS = (
    "name",
    "title",
    "note",
    "preset",
    "steps",
    "seeds",
    "methods",
    "actors",
    "parallel",
    "learner_threads",
    "solo",
    "backfill",
    "carry_every",
    "nice",
    "eval",
    "config",
    "held",
    "extend",
    "slice",
    "requires",
)
_EVAL_KEYS = ("every", "episodes", "camera_sets")
_EXTEND_KEYS = ("methods", "seed", "below", "steps", "measure", "decide_by", "then_seeds")
_SLICE_KEYS = ("stop_margin_s", "min_run_s", "progress_every_s")
_REQUIRES_KEYS = ("max_run_hours",)


@dataclass(frozen=True)
class Extension:
    """Lengthen `methods`' runs of `seed` to `steps` when none of `decide_by`'s runs (default:
    `methods`) reached `below` success on its own cameras at the study budget (`measure`: the
    last evaluation, or the best one). The decision is due once the `decide_by` runs finished;
    `then_seeds` (later seeds) take it too: their runs of `methods` go to `steps` as well."""

    methods: tuple[str, ...]
    seed: int
    below: float
    steps: int
    measure: Measure = "last"
    decide_by: tuple[str, ...] = ()
    """The runs whose success decides (empty: `methods`)."""
    then_seeds: tuple[int, ...] = ()
    """Seeds after `seed` whose runs of `methods` follow the decision (no barrier of their own:
    it is made before they start)."""

    def covers(self, seed: int) -> bool:
        """Whether the extension lengthens `methods`' runs of this seed."""
        return seed == self.seed or seed in self.then_seeds

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.decide_by or self.methods


@dataclass(frozen=True)
class SliceSettings:
    stop_margin_s: float = 120.0
    """SIGINT the runs this long before the slice's deadline (final checkpoint and replay)."""
    min_run_s: float = 600.0
    """No run is started with less time than this (plus the margin) left in the slice."""
    progress_every_s: float = 60.0
    """Seconds between progress lines when the output is not a terminal."""


@dataclass(frozen=True)
class Study:
    name: str
    path: Path
    preset: str
    steps: int
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    title: str = ""
    note: str = ""
    held: Mapping[str, str] = field(default_factory=dict)
    """method -> why it waits."""
    extend: Extension | None = None
    actors: int | None = None
    parallel: int = 1
    learner_threads: int = 2
    solo: tuple[str, ...] = ()
    """Methods whose runs take the whole machine: each starts when no other run is active
    (nothing behind it overtakes it), nothing starts beside it, and its learner gets every
    slot's threads (`threads_of`)."""
    backfill: bool = False
    """While a solo run waits for the runs ahead of it to end, a free slot takes a later run
    whose projected time (`BACKFILL_MARGIN` x its method's measured pace) fits in the wait:
    EASY backfill, the solo run's start is not delayed. A run with no measured pace waits."""
    carry_every: int = 0
    """`study run` keeps a slim copy of each running run's checkpoint (its carry) in
    results/<name>/carry/ once per this many env steps and when the run stops (`study report`
    writes one that is due), and a lost state directory resumes such runs from it
    (experiments/study_carry.py); 0: no carries, a lost run starts over from zero."""
    nice: int = 10
    eval_every: int | None = None
    eval_episodes: int | None = None
    camera_sets: tuple[str, ...] | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    slice: SliceSettings = field(default_factory=SliceSettings)
    max_run_hours: float | None = None
    """Run only on a machine where one run of the slowest method projects under this many
    hours of updates (`[requires]`, experiments/study_pace.py); None: anywhere."""

    def run_id(self, method: str, seed: int) -> str:
        return launch_run_id(self.preset, method, seed)

    def run_ids(self) -> list[str]:
        return [e.run_id for e in entries(self) if not e.extension]

    def threads_of(self, method: str) -> int:
        """The learner threads of a run of `method`: a solo run's are all the slots'."""
        return self.learner_threads * (self.parallel if method in self.solo else 1)


@dataclass(frozen=True)
class Entry:
    """One step of the schedule: train `run_id` until `steps` env steps."""

    run_id: str
    method: str
    seed: int
    steps: int
    extension: bool = False


@dataclass(frozen=True)
class RunView:
    """What the schedule knows of a run."""

    finished_at: int = 0
    """The largest budget the run finished (its learner reached it and `up` exited 0)."""
    steps: int = 0
    """Env steps its learner reached."""


# -- the study file --------------------------------------------------------------------------


class _Checker:
    def __init__(self, path: Path) -> None:
        self.where = path.name

    def fail(self, key: str, value: Any, allowed: str) -> ConfigError:
        return ConfigError(f"{self.where}: {key}={value!r} is invalid: allowed {allowed}")

    def keys(self, table: Mapping[str, Any], allowed: Sequence[str], prefix: str = "") -> None:
        for k in table:
            if k not in allowed:
                raise ConfigError(
                    f"{self.where}: unknown key {prefix + k!r}; allowed: {', '.join(allowed)}"
                )

    def int_(self, key: str, value: Any, low: int) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise self.fail(key, value, f"an integer >= {low}")
        return value

    def num(self, key: str, value: Any, low: float, high: float | None = None) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not ok or value < low or (high is not None and value > high):
            raise self.fail(key, value, f"a number in [{low}, {high}]" if high else f">= {low}")
        return float(value)

    def bool_(self, key: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, value, "true or false")
        return value

    def str_(self, key: str, value: Any) -> str:
        if not isinstance(value, str):
            raise self.fail(key, value, "a string")
        return value

    def table(self, key: str, value: Any) -> Mapping[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key, value, "a table")
        return value

    def str_list(self, key: str, value: Any) -> tuple[str, ...]:
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise self.fail(key, value, "a non-empty list of strings")
        return tuple(value)


def allowed_methods(preset: str) -> list[str]:
    return [*METHODS, *(f"single:{c}" for c in cameras_of(preset)), "single:each"]


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; ConfigError (one line) names the bad key and value."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"STUDY={str(path)!r} is invalid: no such file")
    c = _Checker(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{c.where}: not valid TOML ({e})") from None
    c.keys(data, _TOP_KEYS)
    for key in ("preset", "steps", "seeds", "methods"):
        if key not in data:
            raise ConfigError(f"{c.where}: {key} is missing")
    preset = c.str_("preset", data["preset"])
    if preset not in PRESETS:
        raise c.fail("preset", preset, f"one of {', '.join(PRESETS)}")
    steps = c.int_("steps", data["steps"], 1)
    seeds_raw = data["seeds"]
    if not isinstance(seeds_raw, list) or not seeds_raw:
        raise c.fail("seeds", seeds_raw, "a non-empty list of integers >= 0")
    seeds = tuple(c.int_("seeds", s, 0) for s in seeds_raw)
    if len(set(seeds)) != len(seeds):
        raise c.fail("seeds", seeds_raw, "distinct integers")
    methods = _methods(c, preset, c.str_list("methods", data["methods"]))
    name = c.str_("name", data.get("name", path.stem))
    if not name or any(ch in name for ch in "/\\ *?") or name.startswith("."):
        raise c.fail("name", name, "a non-empty name without '/', '\\', ' ', '*', '?'")
    ev = c.table("eval", data.get("eval", {}))
    c.keys(ev, _EVAL_KEYS, "eval.")
    held_raw = c.table("held", data.get("held", {}))
    held: dict[str, str] = {}
    for m, why in held_raw.items():
        if m not in methods:
            raise c.fail(f"held.{m}", why, f"a reason for one of the methods {', '.join(methods)}")
        if not isinstance(why, str) or not why.strip():
            raise c.fail(f"held.{m}", why, "a non-empty reason (why the method waits)")
        held[m] = why.strip()
    sl = c.table("slice", data.get("slice", {}))
    c.keys(sl, _SLICE_KEYS, "slice.")
    req = c.table("requires", data.get("requires", {}))
    c.keys(req, _REQUIRES_KEYS, "requires.")
    study = Study(
        name=name,
        path=path,
        preset=preset,
        steps=steps,
        seeds=seeds,
        methods=methods,
        title=c.str_("title", data.get("title", "")),
        note=c.str_("note", data.get("note", "")).strip(),
        held=held,
        extend=_extension(c, data.get("extend"), methods, seeds, steps),
        actors=None if "actors" not in data else c.int_("actors", data["actors"], 1),
        parallel=c.int_("parallel", data.get("parallel", 1), 1),
        learner_threads=c.int_("learner_threads", data.get("learner_threads", 2), 1),
        solo=_solo(c, data.get("solo", []), methods),
        backfill=c.bool_("backfill", data.get("backfill", False)),
        carry_every=c.int_("carry_every", data.get("carry_every", 0), 0),
        nice=c.int_("nice", data.get("nice", 10), 0),
        eval_every=None if "every" not in ev else c.int_("eval.every", ev["every"], 1),
        eval_episodes=None if "episodes" not in ev else c.int_("eval.episodes", ev["episodes"], 1),
        camera_sets=None
        if "camera_sets" not in ev
        else c.str_list("eval.camera_sets", ev["camera_sets"]),
        config=c.table("config", data.get("config", {})),
        slice=SliceSettings(
            stop_margin_s=c.num("slice.stop_margin_s", sl.get("stop_margin_s", 120.0), 1.0),
            min_run_s=c.num("slice.min_run_s", sl.get("min_run_s", 600.0), 0.0),
            progress_every_s=c.num("slice.progress_every_s", sl.get("progress_every_s", 60.0), 1),
        ),
        max_run_hours=None
        if "max_run_hours" not in req
        else c.num("requires.max_run_hours", req["max_run_hours"], 0.01),
    )
    if study.nice > 19:
        raise c.fail("nice", study.nice, "an integer in [0, 19]")
    for entry in entries(study):  # every run's config resolves (names the bad config field)
        try:
            run_config(study, entry, runs_dir="runs")
        except ConfigError as err:
            raise ConfigError(f"{c.where}: config of run {entry.run_id}: {err}") from None
    return study


def _methods(c: _Checker, preset: str, raw: tuple[str, ...]) -> tuple[str, ...]:
    allowed = allowed_methods(preset)
    out: list[str] = []
    for m in raw:
        if m == "single:each":
            out += [f"single:{cam}" for cam in cameras_of(preset)]
        elif m in allowed:
            out.append(m)
        else:
            raise c.fail("methods", m, f"names from {', '.join(allowed)}")
    if len(set(out)) != len(out):
        raise c.fail("methods", list(raw), "each method once")
    return tuple(out)


def _solo(c: _Checker, raw: Any, methods: Sequence[str]) -> tuple[str, ...]:
    if not isinstance(raw, list) or not all(isinstance(m, str) for m in raw):
        raise c.fail("solo", raw, f"a list of the study's methods ({', '.join(methods)})")
    for m in raw:
        if m not in methods or raw.count(m) > 1:
            raise c.fail("solo", m, f"the study's methods, each once ({', '.join(methods)})")
    return tuple(raw)


def _extension(
    c: _Checker, raw: Any, methods: Sequence[str], seeds: Sequence[int], steps: int
) -> Extension | None:
    if raw is None:
        return None
    t = c.table("extend", raw)
    c.keys(t, _EXTEND_KEYS, "extend.")
    for key in ("methods", "seed", "below", "steps"):
        if key not in t:
            raise ConfigError(f"{c.where}: extend.{key} is missing")
    ext_methods = c.str_list("extend.methods", t["methods"])
    for m in ext_methods:
        if m not in methods:
            raise c.fail("extend.methods", m, f"methods of the study ({', '.join(methods)})")
    seed = c.int_("extend.seed", t["seed"], 0)
    if seed not in seeds:
        raise c.fail("extend.seed", seed, f"one of the study's seeds {list(seeds)}")
    ext_steps = c.int_("extend.steps", t["steps"], steps + 1)
    measure = t.get("measure", "last")
    if measure not in ("last", "best"):
        raise c.fail("extend.measure", measure, "'last' or 'best'")
    below = c.num("extend.below", t["below"], 0.0, 1.0)
    decide_by = c.str_list("extend.decide_by", t["decide_by"]) if "decide_by" in t else ()
    for m in decide_by:
        if m not in ext_methods:
            raise c.fail("extend.decide_by", m, f"one of extend.methods ({', '.join(ext_methods)})")
    raw_then = t.get("then_seeds", [])
    if not isinstance(raw_then, list):
        raise c.fail("extend.then_seeds", raw_then, "a list of the study's later seeds")
    then_seeds = tuple(c.int_("extend.then_seeds", v, 0) for v in raw_then)
    later = list(seeds)[list(seeds).index(seed) + 1 :]
    for v in then_seeds:
        if v not in later or then_seeds.count(v) > 1:
            raise c.fail("extend.then_seeds", v, f"seeds after extend.seed, each once {later}")
    return Extension(ext_methods, seed, below, ext_steps, measure, decide_by, then_seeds)


# -- the runs' configs and commands ----------------------------------------------------------


def _flatten(prefix: str, value: Any) -> list[str]:
    if isinstance(value, dict):
        return [s for k, v in value.items() for s in _flatten(f"{prefix}{k}.", v)]
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, list):
        text = ",".join(map(str, value))
    else:
        text = str(value)
    return [f"{prefix.rstrip('.')}={text}"]


def _named(study: Study, e: Entry, runs_dir: str | Path) -> dict[str, Any]:
    named: dict[str, Any] = {
        "run": e.run_id,
        "seed": e.seed,
        "steps": e.steps,
        "runs_dir": str(runs_dir),
    }
    named |= method_options(e.method)[0]
    if study.actors is not None:
        named["actors"] = study.actors
    if study.eval_every is not None:
        named["eval_every"] = study.eval_every
    if study.eval_episodes is not None:
        named["eval_episodes"] = study.eval_episodes
    if study.camera_sets is not None:
        named["evaluators"] = ",".join(study.camera_sets)
    return named


def _sets(study: Study, e: Entry) -> list[str]:
    return [
        *_flatten("", dict(study.config)),
        f"agent.threads={study.threads_of(e.method)}",
        *method_options(e.method)[1],
    ]


def run_config(study: Study, e: Entry, *, runs_dir: str | Path) -> RunConfig:
    """The resolved config of an entry's run (what `up_args` makes `up` build)."""
    return o.build_config(study.preset, None, _sets(study, e), **_named(study, e, runs_dir))


def up_args(study: Study, e: Entry, *, runs_dir: str | Path, listen: str) -> list[str]:
    """`mvd-cluster up` arguments of an entry: `up` on an existing run id resumes it."""
    args = cli_args(study.preset, _named(study, e, runs_dir), _sets(study, e))
    return [*args, "--listen", listen, "--no-live"]


def own_camera_set(method: str) -> str:
    """The eval.csv camera_set a method is judged on: its camera, or 'all'."""
    return method.split(":", 1)[1] if method.startswith("single:") else "all"


# -- the schedule (pure) ---------------------------------------------------------------------


def entries(study: Study) -> list[Entry]:
    """Every entry in order (module doc)."""
    out: list[Entry] = []
    ext = study.extend
    for seed in study.seeds:
        block = [Entry(study.run_id(m, seed), m, seed, study.steps) for m in study.methods]
        if ext is not None and ext.covers(seed):
            # right after the last of its inputs: nothing else starts before it is decided
            # (a later seed's: its longer runs go on before the rest of its block)
            last = max(i for i, e in enumerate(block) if e.method in ext.methods)
            longer = [
                Entry(e.run_id, e.method, seed, ext.steps, extension=True)
                for e in block
                if e.method in ext.methods
            ]
            block = block[: last + 1] + longer + block[last + 1 :]
        out += block
    return out


def target_steps(study: Study, run_id: str, extend: bool | None) -> int:
    """The budget a run trains to: the extension's when it is decided on, else the study's."""
    longest = study.steps
    for e in entries(study):
        if e.run_id == run_id and (not e.extension or extend):
            longest = max(longest, e.steps)
    return longest


def extension_inputs(study: Study) -> list[Entry]:
    """The base entries whose results decide the extension."""
    ext = study.extend
    if ext is None:
        return []
    return [
        e
        for e in entries(study)
        if not e.extension and e.seed == ext.seed and e.method in ext.inputs
    ]


def extension_due(study: Study, views: Mapping[str, RunView], extend: bool | None) -> bool:
    """True when the extension is undecided and every (non-held) input run is finished."""
    inputs = extension_inputs(study)
    if extend is not None or not inputs or any(e.method in study.held for e in inputs):
        return False
    return all(views.get(e.run_id, RunView()).finished_at >= e.steps for e in inputs)


def plan(
    study: Study,
    views: Mapping[str, RunView],
    extend: bool | None,
    active: Collection[str] = (),
) -> list[tuple[Entry, Status]]:
    """Every entry with its status: done, held, skipped (extension decided off), waiting
    (on the extension's decision, or behind extension runs not started yet), running
    (`active`), ready. The extension runs start before any run after them; once each is done
    or running, a free slot takes the next run (a core does not idle while the longest
    extension run finishes)."""
    out: list[tuple[Entry, Status]] = []
    inputs_held = any(e.method in study.held for e in extension_inputs(study))
    # the barrier is the deciding seed's extension runs (a later seed's come after it)
    deciding = study.extend.seed if study.extend is not None else None
    ext_entries = [e for e in entries(study) if e.extension and e.seed == deciding]
    ext_started = all(
        e.run_id in active or views.get(e.run_id, RunView()).finished_at >= e.steps
        for e in ext_entries
    )
    barrier_open = extend is False or inputs_held or (extend is True and ext_started)
    past_barrier = False
    for e in entries(study):
        view = views.get(e.run_id, RunView())
        status: Status
        if e.extension:
            past_barrier = True
        if e.method in study.held or (e.extension and inputs_held):
            status = "held"
        elif e.extension and extend is False:
            status = "skipped"
        elif view.finished_at >= e.steps:
            status = "done"
        elif (
            (extend is None or (e.seed != deciding and not barrier_open))
            if e.extension
            else (past_barrier and not barrier_open)
        ):
            status = "waiting"  # on the extension decision, or behind the extension runs
        elif e.run_id in active:
            status = "running"
        else:
            status = "ready"
        out.append((e, status))
    # A run has one row that counts: a done base entry of a run still running its extension
    # stays done; two ready entries of one run (cannot happen with the barrier) would be one.
    return out


def still_to_go(study: Study, views: Mapping[str, RunView], extend: bool | None) -> list[Entry]:
    """One entry per run not finished: its longest (the extension's, unless decided off or
    undecided), in schedule order; held runs are left out."""
    longest: dict[str, Entry] = {}
    for e, status in plan(study, views, extend):
        if status in ("done", "held", "skipped") or (e.extension and not extend):
            continue
        if e.run_id not in longest or e.steps > longest[e.run_id].steps:
            longest[e.run_id] = e
    return list(longest.values())


BACKFILL_MARGIN = 1.25
"""A run is backfilled only if this many times its projected time fits in the solo run's wait:
a pace measured beside one run is not the pace beside another (BENCHMARKS.md, study pace)."""

SecondsLeft = Callable[[Entry], float | None]
"""Projected seconds until an entry's run reaches the entry's target (None: no measured pace)."""


def next_runs(
    study: Study,
    views: Mapping[str, RunView],
    extend: bool | None,
    active: Collection[str],
    slots: int,
    failed: Collection[str] = (),
    seconds_left: SecondsLeft | None = None,
) -> list[Entry]:
    """The next entries to start in `slots` free slots (file order; one entry per run), none of
    `failed` (runs that failed in this slice: not started again). Once the extension is decided
    on, a run it lengthens goes straight to the longer budget (its extension entry), not to
    the study's first. A solo method's run (`Study.solo`) starts only with every slot free and
    alone; while one runs, none starts; while the first ready entry is one waiting for the
    others to end, none starts either, unless the study backfills (`Study.backfill`, with
    `seconds_left`): then a later run starts if `BACKFILL_MARGIN` times its projected time fits
    before the last of the runs ahead of the solo one is projected to end."""
    out: list[Entry] = []
    schedule = plan(study, views, extend, {*active, *failed})
    if any(e.run_id in active and e.method in study.solo for e, _ in schedule):
        return []
    longer = {e.run_id: e for e, _ in schedule if e.extension} if extend else {}
    wait: float | None = None  # set: a solo run waits this long; only runs that fit start
    for e, status in schedule:
        if len(out) >= slots:
            break
        if status != "ready" or e.run_id in {x.run_id for x in out}:
            continue
        e = longer.get(e.run_id, e)
        if wait is not None:
            if e.method in study.solo or seconds_left is None:
                continue
            need = seconds_left(e)
            if need is not None and need * BACKFILL_MARGIN <= wait:
                out.append(e)
            continue
        if e.method in study.solo:
            if not out and slots >= study.parallel:
                return [e]
            wait = _solo_wait(study, schedule, active, out, seconds_left)
            if wait is None:
                return out
            continue
        out.append(e)
    return out


def _solo_wait(
    study: Study,
    schedule: Sequence[tuple[Entry, Status]],
    active: Collection[str],
    starting: Sequence[Entry],
    seconds_left: SecondsLeft | None,
) -> float | None:
    """How long a solo run waits for the machine: until the last of the active and `starting`
    runs is projected to end (their longest entries: the target each trains to); None where the
    study does not backfill or a run's end cannot be projected."""
    if not study.backfill or seconds_left is None:
        return None
    ahead = [e for e, status in schedule if e.run_id in active and status == "running"]
    ahead += list(starting)
    ends: list[float] = []
    for rid in {e.run_id for e in ahead}:
        left = [seconds_left(e) for e in ahead if e.run_id == rid]
        if any(x is None for x in left):
            return None
        ends.append(max(x for x in left if x is not None))
    return max(ends, default=0.0)


@dataclass(frozen=True)
class Projected:
    """A run in a projection: when it starts and ends, in seconds of the machine from now."""

    entry: Entry
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Projection:
    runs: tuple[Projected, ...]
    unknown: tuple[Entry, ...] = ()
    """Entries next in line that no measured pace projects: the projection stops before them."""
    assumed_extension: bool = False
    """The extension was undecided: projected as decided on (the longer case)."""

    @property
    def end_s(self) -> float:
        return max((r.end_s for r in self.runs), default=0.0)


def project(
    study: Study,
    views: Mapping[str, RunView],
    extend: bool | None,
    steps_per_s: Callable[[Entry], float | None],
) -> Projection:
    """The schedule played forward from a stopped state (no run active): `next_runs` with
    backfill as the study has it, each run going at `steps_per_s` (its measured pace), the
    undecided extension taken as decided on. Stops where the next run has no pace."""
    views = dict(views)
    now, assumed = 0.0, False
    running: dict[str, tuple[Entry, float, float, int]] = {}  # id -> entry, start, pace, steps
    runs: list[Projected] = []

    def steps_at(rid: str) -> float:
        e, start, pace, from_steps = running[rid]
        return min(e.steps, from_steps + (now - start) * pace)

    def left(e: Entry) -> float | None:
        if e.run_id in running:
            return max(0.0, e.steps - steps_at(e.run_id)) / running[e.run_id][2]
        pace = steps_per_s(e)
        steps = views.get(e.run_id, RunView()).steps
        return None if pace is None or pace <= 0 else max(0, e.steps - steps) / pace

    for _ in range(4 * len(entries(study)) + 4):
        if extend is None and extension_due(study, views, None):
            extend, assumed = True, True
        solo = any(e.method in study.solo for e, *_ in running.values())
        slots = 0 if solo else study.parallel - len(running)
        for e in next_runs(study, views, extend, set(running), slots, (), left) if slots else []:
            pace = steps_per_s(e)
            if pace is None or pace <= 0:
                return Projection(tuple(runs), (e,), assumed)
            running[e.run_id] = (e, now, pace, views.get(e.run_id, RunView()).steps)
        if not running:
            break
        rid, (e, start, pace, from_steps) = min(
            running.items(), key=lambda kv: kv[1][1] + (kv[1][0].steps - kv[1][3]) / kv[1][2]
        )
        now = start + max(0, e.steps - from_steps) / pace
        del running[rid]
        runs.append(Projected(e, start, now))
        views[rid] = RunView(max(views.get(rid, RunView()).finished_at, e.steps), e.steps)
    return Projection(tuple(runs), (), assumed)


def own_success(
    rows: Sequence[Mapping[str, str]],
    camera_set: str,
    *,
    up_to: int,
    eval_every: int,
    measure: Measure = "last",
) -> float | None:
    """Success on `camera_set` at the budget `up_to` from eval.csv rows (rows with a
    fail_schedule, past the budget's evaluation bin, or without a finite step and success are
    left out): the evaluation at the largest env step ('last'; several rows there are averaged)
    or the best one; None if none."""
    points: list[tuple[int, float]] = []
    for r in rows:
        if r.get("camera_set") != camera_set or r.get("fail_schedule"):
            continue
        step, value = finite_value(r, "env_step"), finite_value(r, "success_rate")
        if step is not None and value is not None and step < up_to + eval_every:
            points.append((int(step), value))
    if not points:
        return None
    if measure == "best":
        return max(v for _, v in points)
    last = max(s for s, _ in points)
    values = [v for s, v in points if s == last]
    return sum(values) / len(values)


def decide_extension(ext: Extension, successes: Mapping[str, float | None]) -> bool:
    """Extend iff no input run reached `ext.below` (a run without evaluations did not)."""
    return all(v is None or v < ext.below for v in successes.values())


def resume_action(
    *, started: bool, trained_under: str | None, current: str, restart: bool
) -> Action:
    """What to do with a run about to be launched: `started` = it has a checkpoint;
    `trained_under` = the code_version() its checkpoints were trained with."""
    if restart:
        return "restart"
    if not started:
        return "start"
    if trained_under == current:
        return "resume"
    return "refuse"


_DURATION = re.compile(r"(?:(\d+(?:\.\d*)?)h)?(?:(\d+(?:\.\d*)?)m)?(?:(\d+(?:\.\d*)?)s?)?")


def parse_duration(text: str) -> float:
    """'150m', '20s', '2h', '1h30m', '90' (seconds) -> seconds; ConfigError otherwise."""
    m = _DURATION.fullmatch(text.strip().lower())
    total = 0.0
    if m is not None:
        total = sum(float(v) * k for v, k in zip(m.groups(), (3600, 60, 1), strict=True) if v)
    if m is None or not total > 0:
        raise ConfigError(
            f"--for={text!r} is invalid: allowed a duration like 150m, 2h, 1h30m, 20s"
        )
    return total


__all__ = [
    "BACKFILL_MARGIN",
    "Entry",
    "Extension",
    "Projected",
    "Projection",
    "RunView",
    "SecondsLeft",
    "SliceSettings",
    "Study",
    "allowed_methods",
    "decide_extension",
    "entries",
    "extension_due",
    "extension_inputs",
    "load_study",
    "next_runs",
    "own_camera_set",
    "own_success",
    "parse_duration",
    "plan",
    "project",
    "resume_action",
    "run_config",
    "still_to_go",
    "target_steps",
    "up_args",
]
