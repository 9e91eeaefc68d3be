"""What the supervisor believes and says (issue 17), without a cluster: progress only from the
learner, one "learner unreachable" line when its router goes silent (not one per child), and
"reachable again" / "resumed" when the run goes on."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
from rich.console import Console

from deploy.supervisor import (
    BUSY_NOTE_S,
    CRASH_LOOP_CRASHES,
    CRASH_LOOP_UPTIME_S,
    STALE_AFTER_S,
    Child,
    Supervisor,
)
from mvd.config import preset
from protocol.messages import Heartbeat, Progress

pytestmark = pytest.mark.timeout(60)


def progress(env_steps: int, *, sender: str = "learner", done: bool = False) -> Progress:
    return Progress(
        run_id="a",
        sender=sender,
        seq=env_steps,
        policy_version=2,
        env_steps=env_steps,
        updates=env_steps // 2,
        replay_size=env_steps,
        replay_bytes=0,
        utd=1.0,
        policy_lag_min=0,
        policy_lag_avg=0.0,
        policy_lag_max=0,
        ingest_steps_per_s=0.0,
        updates_per_s=0.0,
        learner_waiting=False,
        learner_wait_s=0.0,
        actors_should_pause=False,
        allowed_env_steps=1000,
        init_steps_done=True,
        drops={},
        done=done,
    )


def beat(name: str) -> Heartbeat:
    role = "learner" if name == "learner" else "actor" if name.startswith("actor") else "evaluator"
    return Heartbeat(
        run_id="a", sender=name, seq=0, role=role, process_id=name, pid=1, status="running"
    )


@pytest.fixture
def sup(tmp_path: Path) -> Iterator[tuple[Supervisor, Path]]:
    """A supervisor whose children are stand-in processes (alive, never heartbeating by
    themselves), its console written to a file."""
    cfg = preset("smoke", run_id="a", runs_dir=str(tmp_path), total_steps=300)
    screen = tmp_path / "screen.txt"
    console = Console(width=200, file=open(screen, "w"))  # noqa: SIM115
    s = Supervisor(cfg, console=console)
    for c in s.children:
        c.popen = subprocess.Popen(["sleep", "60"])
    try:
        yield s, screen
    finally:
        for c in s.children:
            assert c.popen is not None
            c.popen.kill()
            c.popen.wait(timeout=10)
        console.file.close()


def said(screen: Path, console: Console) -> str:
    console.file.flush()
    return screen.read_text()


def test_progress_counts_only_from_the_learner(sup: tuple[Supervisor, Path]) -> None:
    s, _ = sup
    s.record(progress(100, sender="actor0"))  # a rogue session posing as the learner
    s.record(progress(120, done=True))  # "done" before the budget: would end the run
    assert s.state.progress is None
    assert s.refused.dropped == {"not_from_learner": 1, "implausible_done": 1}
    s.record(progress(150))
    s.record(progress(300, done=True))  # the real end
    assert s.state.progress is not None and s.state.progress.done


def test_a_silent_learner_is_one_line_then_its_return(sup: tuple[Supervisor, Path]) -> None:
    s, screen = sup
    s.record(progress(150))
    for c in s.children:
        s.record(beat(c.name))
    old = time.monotonic() - STALE_AFTER_S - 5
    s.state.heartbeats = dict.fromkeys(s.state.heartbeats, old)  # everyone silent at once
    s._tend()
    text = said(screen, s.console)
    assert text.count("learner unreachable: no heartbeat") == 1, text
    assert "stopped heartbeating" not in text  # not one line per child
    s._tend()
    assert said(screen, s.console).count("learner unreachable") == 1  # said once
    for c in s.children:  # the router is back: everyone's heartbeats arrive again
        s.record(beat(c.name))
    s._tend()
    assert "learner reachable again at env step 150: the run goes on" in said(screen, s.console)
    actor = s.actors[0]
    s.state.heartbeats[actor.name] = old  # one actor hangs, the learner does not
    s._tend()
    assert f"{actor.name} stopped heartbeating" in said(screen, s.console)
    s.state.heartbeats["learner"] = old  # silent again, then it dies: not "reachable again"
    s._tend()
    assert s.learner.popen is not None
    s.learner.popen.kill()
    s.learner.popen.wait(timeout=10)
    s.learner.restart_at = time.monotonic() + 3600  # (its restart is not this test's)
    s._tend()
    assert said(screen, s.console).count("reachable again") == 1


def test_a_restarted_learner_says_where_it_resumed(sup: tuple[Supervisor, Path]) -> None:
    s, screen = sup
    s.record(progress(150))
    s._restarted_at = time.monotonic()  # as _tend sets it when it restarts the learner
    s.record(beat("learner"))
    s._tend()
    assert "resumed" not in said(screen, s.console)  # no progress from the new learner yet
    s.record(progress(140))  # the checkpoint it resumed from
    s._tend()
    assert "learner resumed (restart 0) at env step 140, update 70" in said(screen, s.console)


def test_a_process_that_cannot_write_its_files_is_said(sup: tuple[Supervisor, Path]) -> None:
    s, screen = sup
    hb = beat("learner")
    s.record(hb)
    s.record(replace(hb, counters={"updates": 5, "csv_write_errors": 2}))
    text = said(screen, s.console)
    assert "learner cannot write its files (csv_write_errors 2; disk full?)" in text
    s.record(replace(hb, counters={"csv_write_errors": 3}))  # again within 30 s: not repeated
    assert said(screen, s.console).count("cannot write its files") == 1


def _crash_until_given_up(s: Supervisor, child: Child, limit: int = 4 * CRASH_LOOP_CRASHES) -> int:
    """Tend `child` (argv: a command that fails at once) until the supervisor gives up on it;
    the number of times it was started."""
    child.backoff_s = 0.0  # (the backoff is not this test's)
    starts = 0
    while not child.given_up and starts < limit:
        child.start()
        starts += 1
        assert child.popen is not None
        child.popen.wait(timeout=10)
        s._tend()  # notes the crash, schedules the restart
        s._tend()  # ... and starts it (backoff 0), unless it gave up
        if child.alive:
            child.popen.wait(timeout=10)
    return starts


CRASH = ["sh", "-c", "echo 'RuntimeError: mkldnn_convolution: bf16 path needs avx512bw'; exit 1"]


def test_a_learner_in_a_crash_loop_stops_the_run_with_its_error(
    sup: tuple[Supervisor, Path],
) -> None:
    s, screen = sup
    learner = s.learner
    assert learner.popen is not None
    learner.popen.kill()
    learner.popen.wait(timeout=10)
    learner.argv = CRASH
    starts = _crash_until_given_up(s, learner)
    text = said(screen, s.console)
    assert learner.given_up and s.stopping.is_set() and s.failure == "learner in a crash loop"
    assert learner.quick_crashes == CRASH_LOOP_CRASHES and starts >= CRASH_LOOP_CRASHES
    assert f"learner crashed {CRASH_LOOP_CRASHES} times in a row" in text, text
    assert "its log says: RuntimeError: mkldnn_convolution" in text and "the run stops" in text
    s._tend()
    assert not learner.alive  # never started again


def test_a_crash_after_a_long_life_is_no_loop_and_an_evaluator_loop_leaves_the_run(
    sup: tuple[Supervisor, Path],
) -> None:
    s, screen = sup
    actor, evaluator = s.actors[0], s.evaluators[0]
    for c in (actor, evaluator):
        assert c.popen is not None
        c.popen.kill()
        c.popen.wait(timeout=10)
        c.argv = CRASH
    actor.quick_crashes = CRASH_LOOP_CRASHES - 1
    actor.started_at = time.monotonic() - CRASH_LOOP_UPTIME_S - 1  # it ran for > 5 min
    s._tend()
    assert actor.quick_crashes == 0 and not actor.given_up  # a transient fault: restarted
    _crash_until_given_up(s, evaluator)
    assert evaluator.given_up and not s.stopping.is_set() and s.failure is None
    assert "the run goes on without it" in said(screen, s.console)


def test_a_learner_busy_in_a_long_update_is_said_busy_not_unreachable(
    sup: tuple[Supervisor, Path],
) -> None:
    """The learner's heartbeats come from a thread (protocol.heartbeat) with `loop_s`, the
    seconds its loop has been in one iteration: a long update is one "busy" line per spell."""
    s, screen = sup
    hb = beat("learner")
    for loop_s in (0, BUSY_NOTE_S - 1, BUSY_NOTE_S, BUSY_NOTE_S + 30):
        s.record(replace(hb, counters={"loop_s": loop_s}))
        s._tend()
    text = said(screen, s.console)
    assert text.count(f"learner busy: one iteration of its loop has run {BUSY_NOTE_S} s") == 1
    assert "unreachable" not in text
    s.record(replace(hb, counters={"loop_s": 0}))  # the update ended; the next long one: again
    s.record(replace(hb, counters={"loop_s": BUSY_NOTE_S + 5}))
    assert said(screen, s.console).count("learner busy") == 2
