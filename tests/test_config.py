"""Config resolution: layer order, ``--set`` parsing, presets, and one-line error messages."""

from __future__ import annotations

from pathlib import Path

import pytest

import environments
import presets
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError, deep_merge, parse_sets, resolve_config


def resolve(**kwargs) -> Config:
    args = {"env": None, "preset": None, "config_file": None, "sets": [], "seed": None,
            "backend": None}
    return resolve_config(**{**args, **kwargs})


def test_every_shipped_preset_resolves_and_has_a_description() -> None:
    assert {"smoke", "four-rooms", "four-rooms-per-parameter"} <= set(presets.names())
    for name in presets.names():
        assert resolve(preset=name).description


def test_every_environment_has_a_default_and_a_per_parameter_preset() -> None:
    for env in environments.names():
        default, per_parameter = resolve(preset=env), resolve(preset=f"{env}-per-parameter")
        assert default.env == per_parameter.env == env
        assert (default.estimator, per_parameter.estimator) == ("pathwise", "per-parameter")
        assert resolve(env=env).model_dump() == default.model_dump()


def test_unknown_preset_names_the_valid_ones() -> None:
    with pytest.raises(presets.UnknownPresetError, match="smoke"):
        presets.load("nope")


def test_smoke_preset_sets_its_numbers_over_the_defaults() -> None:
    config = resolve(preset="smoke")
    raw = presets.load("smoke")
    expected = (raw["budget"]["updates"], raw["interaction"]["skills_per_phase"])
    assert (config.budget.updates, config.interaction.skills_per_phase) == expected
    assert config.policy.hidden == [16]
    assert config.reward.lr == Config().reward.lr


def test_default_preset_is_the_one_named_after_the_env() -> None:
    assert resolve() == resolve(preset="four-rooms")
    preset_updates = presets.load("four-rooms")["budget"]["updates"]
    assert resolve(env="four-rooms").budget.updates == preset_updates


def test_layers_apply_in_order_preset_file_set_flags(tmp_path: Path) -> None:
    file = tmp_path / "run.yaml"
    file.write_text("seed: 1\nbudget: {updates: 7}\nreward: {batch: 32}\n")
    config = resolve(preset="smoke", config_file=file, sets=["reward.batch=16", "seed=2"], seed=3)
    assert config.budget.updates == 7  # file over preset
    assert config.reward.batch == 16  # --set over file
    assert config.seed == 3  # flag over --set
    # the preset's value is kept where nothing overrides it
    assert config.reward.inner_steps == presets.load("smoke")["reward"]["inner_steps"]


def test_scientific_notation_becomes_a_float_via_set_and_file(tmp_path: Path) -> None:
    file = tmp_path / "run.yaml"
    file.write_text("reward:\n  lr: 1e-3\n")
    assert resolve(config_file=file).reward.lr == 0.001
    config = resolve(sets=["policy.lr=1e-3", "budget.seconds=1e-3"])
    assert (config.policy.lr, config.budget.seconds) == (0.001, 0.001)


def test_set_values_are_yaml() -> None:
    sets = ["policy.hidden=[8, 8]", "budget.seconds=null", "skill_side.learn=false"]
    assert parse_sets(sets) == {
        "policy": {"hidden": [8, 8]},
        "budget": {"seconds": None},
        "skill_side": {"learn": False},
    }


def test_deep_merge_keeps_sibling_keys() -> None:
    assert deep_merge({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}}) == {"a": {"b": 1, "c": 3}}


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"sets": ["reward.nope=1"]}, "unknown config key 'reward.nope'; valid keys of 'reward':"),
        ({"sets": ["nope=1"]}, "unknown config key 'nope'; valid keys: algo, backend"),
        ({"sets": ["reward.batch=many"]}, "'reward.batch': Input should be a valid integer"),
        ({"sets": ["reward.batch=0"]}, "config key 'reward.batch': Input should be greater than"),
        ({"sets": ["estimator=magic"]}, "Input should be 'pathwise', 'per-parameter' or 'paper'"),
        ({"sets": ["reward.batch"]}, "expected key.path=value"),
        ({"sets": ["reward.batch=[1"]}, "not valid YAML"),
        ({"backend": "tf"}, "config key 'backend': Input should be 'jax' or 'torch'"),
        ({"env": "nowhere"}, "unknown environment 'nowhere'; choose one of: four-rooms"),
        ({"preset": "nope"}, "unknown preset 'nope'; choose one of:"),
        ({"seed": -1}, "config key 'seed': Input should be greater than or equal to 0"),
        ({"config_file": Path("missing.yaml")}, "config file 'missing.yaml' does not exist"),
    ],
)
def test_bad_input_is_one_line_naming_key_and_problem(kwargs: dict, expected: str) -> None:
    with pytest.raises(ConfigError) as caught:
        resolve(**kwargs)
    message = str(caught.value)
    assert expected in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("reward:\n  nope: 1\n", "unknown config key 'reward.nope'"),
        ("- 1\n- 2\n", "must hold a YAML mapping"),
        ("reward: [1\nbatch: 2\n", "is not valid YAML at line 2"),
    ],
)
def test_bad_config_file_is_one_line(tmp_path: Path, text: str, expected: str) -> None:
    file = tmp_path / "bad.yaml"
    file.write_text(text)
    with pytest.raises(ConfigError) as caught:
        resolve(config_file=file)
    assert expected in str(caught.value)
    assert "\n" not in str(caught.value)
