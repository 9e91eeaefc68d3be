"""Key expressions: exact strings, name validation, wildcard matching, the wiring table."""

from __future__ import annotations

import dataclasses

import pytest

from protocol import keys, messages

pytestmark = pytest.mark.timeout(30)


def test_keys_are_the_documented_strings() -> None:
    r = "run-1"
    assert keys.transitions_key(r, "actor-0") == "mvd/run-1/transitions/actor-0"
    assert keys.transitions_all_key(r) == "mvd/run-1/transitions/*"
    assert keys.weights_key(r) == "mvd/run-1/weights"
    assert keys.latest_weights_key(r) == "mvd/run-1/weights/latest"
    assert keys.progress_key(r) == "mvd/run-1/progress"
    assert keys.eval_key(r, "all") == "mvd/run-1/eval/all"
    assert keys.eval_all_key(r) == "mvd/run-1/eval/*"
    assert keys.heartbeat_key(r, "learner", "l0") == "mvd/run-1/heartbeat/learner/l0"
    assert keys.alive_key(r, "evaluator", "eval-all") == "mvd/run-1/alive/evaluator/eval-all"
    assert keys.alive_all_key(r) == "mvd/run-1/alive/*/*"
    assert keys.policy_act_key(r) == "mvd/run-1/policy/act"
    assert keys.config_key(r) == "mvd/run-1/config"


@pytest.mark.parametrize(
    "name", ["all", "first_person+third_person_side", "cam_a", "panda-reach_2024.01.01", "x=1,y:2"]
)
def test_valid_names(name: str) -> None:
    assert keys.eval_key("r", name).endswith("/" + name)
    assert keys.check_name(name) == name


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "a b",
        "a/b",
        "a*",
        "**",
        "$x",
        "a$*",
        "#frag",
        "what?",
        "tab\there",
        "new\nline",
        "@admin",
        "café",
        "x" * 200,
    ],
)
def test_invalid_names_raise_naming_the_value(bad: str) -> None:
    for build in (
        lambda: keys.transitions_key(bad, "a"),
        lambda: keys.transitions_key("r", bad),
        lambda: keys.eval_key("r", bad),
        lambda: keys.heartbeat_key("r", "actor", bad),
    ):
        with pytest.raises(ValueError) as e:
            build()
        assert (repr(bad[:40]) in str(e.value)) or (bad == "" and "empty" in str(e.value))


def test_non_str_and_unknown_role() -> None:
    with pytest.raises(ValueError, match="must be a str"):
        keys.weights_key(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'janitor'"):
        keys.alive_key("r", "janitor", "x")


def test_parse_alive_key() -> None:
    assert keys.parse_alive_key(keys.alive_key("r", "actor", "a7")) == ("r", "actor", "a7")
    for bad in ["mvd/r/alive/actor", "foo/r/alive/actor/a", "mvd/r/heartbeat/actor/a"]:
        with pytest.raises(ValueError):
            keys.parse_alive_key(bad)


@pytest.mark.parametrize(
    ("expr", "key", "hit"),
    [
        ("mvd/r/transitions/*", "mvd/r/transitions/a0", True),
        ("mvd/r/transitions/*", "mvd/r/transitions", False),
        ("mvd/r/transitions/*", "mvd/r/transitions/a0/x", False),
        ("mvd/r/**", "mvd/r", True),
        ("mvd/r/**", "mvd/r/weights/latest", True),
        ("mvd/r/weights", "mvd/r/weights/latest", False),
        ("mvd/*/alive/*/*", "mvd/r/alive/actor/a0", True),
        ("mvd/**/a0", "mvd/r/alive/actor/a0", True),
        ("mvd/**/a0", "mvd/r/alive/actor/a1", False),
        ("mvd/r/eval/*", "mvd/q/eval/all", False),
        ("**", "anything/at/all", True),
        ("a/*/c", "a/**", True),  # two expressions that share a key
    ],
)
def test_key_intersects(expr: str, key: str, hit: bool) -> None:
    assert keys.key_intersects(expr, key) is hit
    assert keys.key_intersects(key, expr) is hit


def test_wiring_lists_every_key_with_a_known_message() -> None:
    wires = keys.wiring("r")
    names = {t.__name__ for t in messages.MESSAGE_TYPES}
    covered = set()
    for w in wires:
        concrete = (
            w.key.replace("<actor_id>", "a0")
            .replace("<role>", "actor")
            .replace("<id>", "a0")
            .replace("<camera_set>", "all")
        )
        assert keys.key_intersects(w.subscribe, concrete), w
        assert w.publishers and w.subscribers, w
        for part in filter(None, w.message.split("/")):
            assert part in names, w
            covered.add(part)
        assert set(w.publishers + w.subscribers) <= set(keys.ROLES), w
    assert covered == names
    # the transitions and weights are the messages that must never be silently dropped
    assert {w.message: w.congestion for w in wires}["TransitionChunk"] == "block"
    assert {w.message: w.congestion for w in wires}["Weights"] == "block"
    # a publisher's congestion control is its key's row (tests/test_wiring_runtime.py: per role)
    assert keys.congestion_for(keys.heartbeat_key("r", "actor", "a0")) == "drop"
    assert keys.congestion_for(keys.transitions_key("r", "actor0")) == "block"
    assert keys.congestion_for("bench/anything") == "block"  # outside the wiring
    assert keys.wire_for(keys.latest_weights_key("r")).kind == "queryable"  # type: ignore[union-attr]
    assert keys.wire_for(keys.alive_key("r", "actor", "a0")) is None  # liveliness: no puts


def test_protocol_imports_neither_torch_nor_mvd() -> None:
    import subprocess
    import sys

    code = (
        "import sys, protocol, protocol.zenoh_transport\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'mvd'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_the_keys_that_name_their_publisher_fix_those_fields_of_the_message() -> None:
    r = "run-1"
    assert keys.fixed_by_key(keys.transitions_key(r, "actor0")) == {"sender": "actor0"}
    assert keys.fixed_by_key(keys.heartbeat_key(r, "evaluator", "eval-all")) == {
        "role": "evaluator",
        "process_id": "eval-all",
        "sender": "eval-all",
    }
    assert keys.fixed_by_key(keys.eval_key(r, "a+b")) == {"camera_set": "a+b"}
    for free in (keys.weights_key(r), keys.progress_key(r), "other/r/transitions/a", "x"):
        assert keys.fixed_by_key(free) == {}
    # every field a key fixes is a field of the message its wire carries (a renamed field
    # would pass the check unseen: `receive` reads it with getattr)
    sample = {"<actor_id>": "actor0", "<role>": "actor", "<id>": "actor0", "<camera_set>": "all"}
    fixed_any = 0
    for wire in keys.wiring(r):
        key = wire.key
        for slot, value in sample.items():
            key = key.replace(slot, value)
        fixed = keys.fixed_by_key(key)
        if fixed:
            fields = {f.name for f in dataclasses.fields(getattr(messages, wire.message))}
            assert set(fixed) <= fields, (wire.key, wire.message)
            fixed_any += 1
    assert fixed_any == 3  # transitions, heartbeats, evaluations
