"""The golden test: the production update's numbers against the values stored in the repo.

A change to the math of the update (a loss, an optimiser, a step's order, a default) changes
these numbers. If the change is intended, regenerate the stored values and commit them with a
message that says so:

    python -m mvd.golden --write && git add mvd/golden.json

A learning study records `mvd.golden.code_version()` and refuses to resume across a change.
"""

from __future__ import annotations

import pytest

from mvd import golden

HOW_TO_UPDATE = (
    "The learner update no longer gives the stored golden values (mvd/golden.json).\n"
    "If you changed the math on purpose, run `python -m mvd.golden --write`, commit "
    "mvd/golden.json and say so in the commit message (a running learning study will refuse "
    "to resume across the change: see experiments/study.py). If not, your change altered the "
    "update by accident. Mismatches:\n"
)


@pytest.mark.parametrize("name", sorted(golden._configs()))
def test_update_matches_the_stored_golden_values(name: str) -> None:
    if name not in golden.computable():
        pytest.skip(f"{name}: this CPU has no oneDNN bf16 convolution (AVX2 only)")
    got = golden.compute([name])
    problems = golden.compare(got, {name: golden.stored()[name]})
    assert not problems, HOW_TO_UPDATE + "\n".join(problems)


def test_golden_configurations_are_the_production_ones() -> None:
    """84 px, the paper's networks, both bases with MVD, fp32 and bf16 + channels_last."""
    configs = golden._configs()
    assert set(configs) == {
        "sac_ae-mvd-float32",
        "sac_ae-mvd-bfloat16",
        "drq-mvd-float32",
        "drq-mvd-bfloat16",
    }
    for name, (cfg, spec) in configs.items():
        assert spec.image_shape[1:] == (84, 84), name
        assert (cfg.hidden_dim, cfg.feature_dim, cfg.num_filters, cfg.num_conv_layers) == (
            1024,
            50,
            32,
            4,
        ), name
        assert cfg.method == "mvd" and cfg.base == name.split("-")[0], name
        assert cfg.channels_last == (cfg.precision == "bfloat16"), name


def test_compare_flags_a_changed_value() -> None:
    want = golden.stored()
    name = "sac_ae-mvd-float32"
    bad = {k: {**v, "stats": [dict(s) for s in v["stats"]]} for k, v in want.items()}
    bad[name]["stats"][0]["critic_loss"] *= 1.001
    problems = golden.compare(bad, want)
    assert len(problems) == 1 and "update 0 critic_loss" in problems[0]
    assert golden.compare(want, want) == []
