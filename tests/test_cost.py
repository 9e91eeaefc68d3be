"""The cost said before a run starts (deploy/cost.py, issue 32): the steps and updates always,
the updates' time from this machine's measured pace where the run is big enough to probe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy import cost
from mvd.config import preset


@pytest.fixture()
def cache_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv(cost.NO_ESTIMATE_ENV, raising=False)
    return tmp_path


def test_a_small_run_says_its_steps_and_updates_without_a_probe(cache_home: Path) -> None:
    cfg = preset("smoke", total_steps=400, learner={"init_steps": 100, "updates_per_step": 0.25})
    e = cost.estimate(cfg)
    assert (e.env_steps, e.updates, e.s_per_update) == (400, 75, None)  # (400 - 100) x 0.25
    assert e.line("run r") == "run r: 400 env steps, 75 updates"
    assert not cost.cache_path().exists()  # nothing measured, nothing written


def test_a_cached_pace_gives_the_time_of_what_is_left(cache_home: Path) -> None:
    cfg = preset("panda-reach", total_steps=250_000)
    cost.cache_path().parent.mkdir(parents=True)
    cost.cache_path().write_text(json.dumps({cost._key(cfg): 2.0}))
    e = cost.estimate(cfg, from_steps=100_000)  # a resume: 150,000 steps, 150,000 updates left
    assert (e.env_steps, e.updates, e.cached) == (150_000, 150_000, True)
    assert e.hours == pytest.approx(150_000 * 2.0 / 3600)
    assert "the updates alone take 3.5 days on this machine (2.00 s each, measured once" in (
        e.line("run r")
    )
    line = cost.total_line("sweep", [(cfg, 0), (cfg, 249_000)])
    assert line.startswith("sweep: 2 runs to go, 251,000 env steps, 250,000 updates")
    assert "5.8 days" in line  # 250,000 x 2 s


def test_another_cpu_or_shape_is_not_taken_from_the_cache(
    cache_home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = preset("panda-reach")
    cost.cache_path().parent.mkdir(parents=True)
    cost.cache_path().write_text(json.dumps({cost._key(cfg): 2.0}))
    other = preset("panda-reach", agent={"batch_size": 64})
    assert cost.seconds_per_update(other, measure=False) == (None, False)
    monkeypatch.setenv(cost.NO_ESTIMATE_ENV, "1")  # and the switch skips probing altogether
    assert cost.estimate(other).s_per_update is None


def test_a_probe_measures_the_runs_own_update_once(cache_home: Path) -> None:
    cfg = preset("smoke", total_steps=100_000, agent={"threads": 1})  # big enough to probe
    said: list[str] = []
    first = cost.estimate(cfg, say=said.append)
    assert first.s_per_update is not None and first.s_per_update > 0 and not first.cached
    assert said and "measuring this run's update" in said[0]
    again = cost.estimate(cfg, say=said.append)
    assert again.cached and again.s_per_update == first.s_per_update and len(said) == 1


def test_durations_read_as_a_person_says_them() -> None:
    assert [cost.duration(h) for h in (0.001, 0.5, 1.0, 5.44, 47.9, 48.0, 100.0)] == [
        "1 min",
        "30 min",
        "1.0 h",
        "5.4 h",
        "47.9 h",
        "2.0 days",
        "4.2 days",
    ]
