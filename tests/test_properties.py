"""Property-based tests (hypothesis): config parsing and ``--set`` values, and every environment.

Config: numbers in any notation YAML or Python accepts reach the config as the number they spell
(``1e-3`` is a string to PyYAML and a float after validation); any text for any key either gives
a valid config that survives a round trip through a config file, or one :class:`ConfigError`
line, never a traceback. Environments (every registered one, so new ones are covered): actions
anywhere in or on the bounds, or far outside them, give finite outputs of the declared shapes,
the same as the actions clipped to the bounds; NaN or infinity is a clear
:class:`NonFiniteActionError`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

import environments
from environments import NonFiniteActionError
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError, read_config_file, resolve_config

CONFIG_EXAMPLES = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
ENV_EXAMPLES = settings(max_examples=15, deadline=None)


def resolve(sets: list[str]) -> Config:
    return resolve_config(None, "smoke", None, sets, None, None)


def key_paths(model: type[BaseModel] = Config, prefix: str = "") -> list[str]:
    """Every leaf key of the config, dotted: ``budget.updates``, ``policy.hidden``, ..."""
    paths = []
    for name, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            paths.extend(key_paths(annotation, f"{prefix}{name}."))
        else:
            paths.append(f"{prefix}{name}")
    return paths


KEYS = key_paths()
POSITIVE_FLOAT_KEYS = ["policy.lr", "reward.lr", "reward.kl_critic_lr", "skill_side.lr"]
SPELLINGS = [repr, "{:e}".format, "{:E}".format, "{:.3g}".format, "{:.6e}".format]


def test_key_paths_cover_the_config() -> None:
    assert {"budget.updates", "policy.lr", "logging.keep_checkpoints", "seed"} <= set(KEYS)
    assert len(KEYS) > 40


@CONFIG_EXAMPLES
@given(
    key=st.sampled_from(POSITIVE_FLOAT_KEYS),
    value=st.floats(min_value=1e-30, max_value=1e30, allow_nan=False, allow_infinity=False),
    spell=st.sampled_from(SPELLINGS),
)
def test_a_positive_float_in_any_notation_is_that_float(key: str, value: float, spell) -> None:
    text = spell(value)
    section, name = key.split(".")
    assert getattr(getattr(resolve([f"{key}={text}"]), section), name) == float(text)


@pytest.mark.parametrize("text", ["1e-3", "1E-3", "1.0e-3", "0.001", "1e-03", "+1e-3", ".001"])
def test_scientific_notation_yaml_reads_as_text_is_a_float(text: str) -> None:
    assert resolve([f"policy.lr={text}"]).policy.lr == 0.001


@pytest.mark.parametrize("text", [".nan", "nan", ".inf", "-.inf", "1e400", "inf"])
def test_non_finite_numbers_are_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="'policy.lr'"):
        resolve([f"policy.lr={text}"])


@CONFIG_EXAMPLES
@given(value=st.integers(min_value=-(10**6), max_value=10**6))
def test_an_integer_key_takes_integers_in_range_and_names_itself_otherwise(value: int) -> None:
    if value >= 1:
        assert resolve([f"reward.batch={value}"]).reward.batch == value
    else:
        with pytest.raises(ConfigError, match="'reward.batch'.*greater than or equal to 1"):
            resolve([f"reward.batch={value}"])


def test_seeds_are_32_bit() -> None:
    assert resolve(["seed=4294967295"]).seed == 2**32 - 1
    with pytest.raises(ConfigError, match="'seed'.*less than or equal to 4294967295"):
        resolve(["seed=4294967296"])  # would be the same JAX key as seed 0


YAML_TEXT = st.one_of(
    st.text(max_size=30),
    st.sampled_from(
        ["2001-13-45", "2001-02-30 25:61:61", "&a [*a]", "[" * 2000, "[" * 400 + "]" * 400]
        + ["{a: 1}", "[1, 2]", "null", "~", "yes", "0x1F", "1_000", "!!binary AAAA", "'1'"]
    ),
    st.floats().map(repr),
    st.integers().map(str),
)


@CONFIG_EXAMPLES
@given(key=st.sampled_from(KEYS), text=YAML_TEXT)
def test_any_text_for_any_key_is_a_config_or_one_config_error(
    key: str, text: str, tmp_path: Path
) -> None:
    try:
        config = resolve([f"{key}={text}"])
    except ConfigError as error:
        assert "\n" not in str(error) and str(error)
        return
    file = tmp_path / "config.yaml"
    file.write_text(yaml.safe_dump(config.model_dump(mode="json")), "utf-8")
    assert resolve_config(None, None, file, [], None, None) == config


@CONFIG_EXAMPLES
@given(
    parts=st.lists(st.text(min_size=0, max_size=8), min_size=1, max_size=4),
    text=st.text(max_size=10),
)
def test_any_key_path_is_a_config_or_one_config_error(parts: list[str], text: str) -> None:
    try:
        resolve([f"{'.'.join(parts)}={text}"])
    except ConfigError as error:
        assert "\n" not in str(error)


@CONFIG_EXAMPLES
@given(text=st.one_of(st.text(max_size=80), YAML_TEXT))
def test_any_config_file_is_a_config_or_one_config_error(text: str, tmp_path: Path) -> None:
    file = tmp_path / "config.yaml"
    file.write_text(text, "utf-8")
    try:
        read_config_file(file)
        resolve_config(None, None, file, [], None, None)
    except ConfigError as error:
        assert "\n" not in str(error)


# --- environments ----------------------------------------------------------------------------

ENV_NAMES = environments.names()
KINDS = ("inside", "low", "high", "huge", "-huge")


@st.composite
def actions_for(draw: Any, env: environments.Environment) -> np.ndarray:
    """A batch of actions mixing values inside the bounds, on them and at +-1e30."""
    batch = draw(st.integers(1, 4))
    kinds = draw(
        st.lists(
            st.sampled_from(KINDS), min_size=env.action_dim * batch, max_size=env.action_dim * batch
        )
    )
    fractions = draw(
        st.lists(
            st.floats(0.0, 1.0), min_size=env.action_dim * batch, max_size=env.action_dim * batch
        )
    )
    low = np.tile(env.action_low, batch)
    high = np.tile(env.action_high, batch)
    values = {
        "inside": low + np.asarray(fractions) * (high - low),
        "low": low,
        "high": high,
        "huge": np.full_like(low, 1e30),
        "-huge": np.full_like(low, -1e30),
    }
    flat = np.array([values[kind][i] for i, kind in enumerate(kinds)], dtype=np.float32)
    return flat.reshape(batch, env.action_dim)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_every_environment_gives_finite_outputs_for_any_finite_action(name: str) -> None:
    env = environments.get_environment(name)

    @ENV_EXAMPLES
    @given(a=actions_for(env), seed=st.integers(0, 2**32 - 1))
    def check(a: np.ndarray, seed: int) -> None:
        a = env.validate_actions(a)
        noise = env.sample_noise(np.random.default_rng(seed), a.shape[0])
        s_n, truth = (np.asarray(x) for x in env.execute(a, noise))
        assert s_n.shape == (a.shape[0], env.obs_dim)
        assert truth.shape == (a.shape[0], env.truth_dim)
        assert np.all(np.isfinite(s_n)) and np.all(np.isfinite(truth))
        clipped = np.clip(a, env.action_low, env.action_high)
        s_clip, truth_clip = (np.asarray(x) for x in env.execute(clipped, noise))
        np.testing.assert_array_equal(s_n, s_clip)
        np.testing.assert_array_equal(truth, truth_clip)

    check()


@pytest.mark.parametrize("name", ENV_NAMES)
def test_every_environment_refuses_nan_and_infinity_clearly(name: str) -> None:
    env = environments.get_environment(name)

    @ENV_EXAMPLES
    @given(
        a=actions_for(env),
        bad=st.sampled_from([math.nan, math.inf, -math.inf]),
        where=st.tuples(st.integers(0, 3), st.integers(0, 10_000)),
    )
    def check(a: np.ndarray, bad: float, where: tuple[int, int]) -> None:
        a = a.copy()
        row, column = where[0] % a.shape[0], where[1] % a.shape[1]
        a[row, column] = bad
        with pytest.raises(NonFiniteActionError, match=f"{name}: 1 of {a.shape[0]} actions"):
            env.validate_actions(a)

    check()
