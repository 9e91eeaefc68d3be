from __future__ import annotations

from pathlib import Path

import pytest

from mvd.config import (
    PRESETS,
    ConfigError,
    RunConfig,
    apply_overrides,
    eval_camera_sets,
    load_config_file,
    preset,
    save_config,
    train_cameras,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_constructs_and_round_trips(name: str, tmp_path: Path) -> None:
    cfg = preset(name)
    path = tmp_path / "config.json"
    save_config(cfg, path)
    assert RunConfig.from_dict(load_config_file(path)) == cfg


def test_presets_follow_the_paper_table() -> None:
    reach, soccer = preset("panda-reach"), preset("metaworld-soccer")
    assert (reach.agent.base, reach.env.frame_stack, reach.env.proprio) == ("sac_ae", 1, False)
    assert (soccer.agent.base, soccer.env.frame_stack, soccer.env.proprio) == ("drq", 3, True)
    for cfg in (reach, soccer):
        a = cfg.agent
        assert (a.batch_size, a.lr, a.alpha_lr, a.init_temperature) == (128, 1e-3, 1e-4, 0.1)
        assert (a.critic_tau, a.actor_update_every, a.discount) == (0.01, 2, 0.99)
        assert (a.actor_log_std_min, a.actor_log_std_max, a.mvd.temperature) == (-10, 2, 0.1)
        assert (cfg.learner.replay_capacity, cfg.learner.init_steps) == (100_000, 1000)
        assert cfg.env.image_size == 84
    assert len(train_cameras(reach)) == 3 and len(train_cameras(soccer)) == 2


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        ({"agent": {"base": "ppo"}}, "agent.base"),
        ({"agent": {"batch_size": 0}}, "agent.batch_size"),
        ({"agent": {"discount": 1.5}}, "agent.discount"),
        ({"agent": {"mvd": {"similarity": "l2"}}}, "agent.mvd.similarity"),
        ({"env": {"cameras": ("nope",)}}, "env.cameras"),
        ({"env": {"frame_stack": 0}}, "env.frame_stack"),
        ({"learner": {"updates_per_step": -1.0}}, "learner.updates_per_step"),
        ({"run_id": "a/b"}, "run_id"),
        ({"network": {"codec": "gzip"}}, "network.codec"),
        ({"evaluator": {"camera_sets": ("first_person+bogus",)}}, "evaluator.camera_sets"),
    ],
)
def test_invalid_values_name_the_field(overrides: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")) as info:
        preset("panda-reach", **overrides)
    assert "allowed" in str(info.value) or "known" in str(info.value)


def test_single_method_needs_one_camera() -> None:
    with pytest.raises(ConfigError, match=r"env\.cameras"):
        preset("panda-reach", agent={"method": "single"})
    cfg = preset("panda-reach", agent={"method": "single"}, env={"cameras": ("first_person",)})
    assert train_cameras(cfg) == ("first_person",)


def test_dotted_overrides_parse_strings_to_field_types() -> None:
    cfg = apply_overrides(
        preset("panda-reach"),
        {
            "agent.batch_size": "32",
            "agent.mvd.variant": "reference",
            "env.cameras": "first_person,third_person_side",
            "learner.save_replay": "false",
            "agent.lr": "3e-4",
        },
    )
    assert cfg.agent.batch_size == 32 and cfg.agent.mvd.variant == "reference"
    assert cfg.env.cameras == ("first_person", "third_person_side")
    assert cfg.learner.save_replay is False and cfg.agent.lr == 3e-4
    with pytest.raises(ConfigError, match=r"agent\.nope"):
        apply_overrides(cfg, {"agent.nope": "1"})


def test_toml_and_yaml_files_load(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text(
        'seed = 3\n[agent]\nbatch_size = 64\n[agent.mvd]\nvariant = "reference"\n'
    )
    (tmp_path / "b.yaml").write_text(
        "seed: 4\nenv:\n  cameras: [first_person, third_person_front]\n"
    )
    a = RunConfig.from_dict(load_config_file(tmp_path / "a.toml"))
    b = RunConfig.from_dict(load_config_file(tmp_path / "b.yaml"))
    assert (a.seed, a.agent.batch_size, a.agent.mvd.variant) == (3, 64, "reference")
    assert b.seed == 4 and b.env.cameras == ("first_person", "third_person_front")


def test_eval_camera_sets_expand() -> None:
    cfg = preset("panda-reach", evaluator={"camera_sets": ("all", "each")})
    sets = eval_camera_sets(cfg)
    assert sets[0] == train_cameras(cfg) and len(sets) == 4
    subsets = eval_camera_sets(preset("panda-reach", evaluator={"camera_sets": ("subsets",)}))
    assert len(subsets) == 7 and len(set(subsets)) == 7
