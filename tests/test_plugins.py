"""Plug-in environments: entry points of ``opeb.environments``, ``module:factory`` and options."""

from __future__ import annotations

from pathlib import Path

import pytest

import environments
from environments import EnvironmentSpecError, UnknownEnvironmentError, get_environment
from environments.plugins import merge_specs, parse_spec
from opeb_cli.app import app

PLUGIN_DIR = Path(__file__).parent / "plugin_pkg"


@pytest.fixture(autouse=True)
def fresh_registry():
    """Built environments are cached per spec; every test starts without them."""
    environments._build.cache_clear()
    yield
    environments._build.cache_clear()


@pytest.fixture
def plugin(monkeypatch: pytest.MonkeyPatch) -> None:
    """The toy package on ``sys.path``, as if installed: its entry points become visible."""
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))


def test_an_entry_point_is_found_only_when_its_package_is_installed(monkeypatch) -> None:
    with pytest.raises(UnknownEnvironmentError, match="unknown environment 'toy-line'"):
        get_environment("toy-line")
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    env = get_environment("toy-line")
    assert (env.n_steps, env.obs_dim, env.action_dim) == (3, 1, 3)
    rows = {row.name: row.source for row in environments.listing()}
    assert rows["toy-line"] == "plug-in opeb_toy_plugin:make_line from opeb-toy-plugin 0.1.0"
    assert rows["four-rooms"] == "built-in"
    assert "gym:ENV_ID" in rows


def test_options_reach_the_factory_as_typed_keywords(plugin) -> None:
    env = get_environment("toy-line?n=5&skill_dim=2")
    assert (env.n_steps, env.skill_dim, env.action_dim) == (5, 2, 5)
    with pytest.raises(EnvironmentSpecError, match="refused the options"):
        get_environment("toy-line?steps=5")
    with pytest.raises(EnvironmentSpecError, match="takes no options"):
        get_environment("toy-line-object?n=5")
    assert get_environment("toy-line-object").n_steps == 3


def test_an_import_path_needs_no_entry_point(plugin) -> None:
    environments.allow_all_code()  # as --trust-env does; test_hostile_inputs checks the refusal
    assert get_environment("opeb_toy_plugin:make_line?n=2").n_steps == 2
    with pytest.raises(EnvironmentSpecError, match="has no 'nothing'"):
        get_environment("opeb_toy_plugin:nothing")
    with pytest.raises(EnvironmentSpecError, match="cannot import 'no_such_package_xyz'"):
        get_environment("no_such_package_xyz:make")
    with pytest.raises(EnvironmentSpecError, match="returned str, not an environments.Environment"):
        get_environment("os:getcwd")


def test_specs_parse_and_merge_options() -> None:
    spec = parse_spec("gym:X?n=60&skill_dim=2&scale=0.5&flag=true&name=a")
    assert spec.options == {"n": 60, "skill_dim": 2, "scale": 0.5, "flag": True, "name": "a"}
    assert str(spec) == "gym:X?n=60&skill_dim=2&scale=0.5&flag=true&name=a"
    assert merge_specs("gym:X?n=60&skill_dim=2", "gym:X?n=30") == "gym:X?n=30&skill_dim=2"
    assert merge_specs("gym:X?n=60", "gym:Y") == "gym:Y"
    with pytest.raises(EnvironmentSpecError, match="not key=value"):
        parse_spec("gym:X?n")
    with pytest.raises(EnvironmentSpecError, match="takes no options"):
        get_environment("four-rooms?n=3")


def test_cli_lists_plugins_with_their_source_and_trains_on_one(
    plugin, runner, workdir, fake_backend, monkeypatch
) -> None:
    monkeypatch.setenv("COLUMNS", "250")  # rich's table width: keep each row on one line
    listed = runner.invoke(app, ["envs", "list"])
    assert listed.exit_code == 0, listed.output
    line = next(row for row in listed.output.splitlines() if "toy-line " in row)
    assert "opeb-toy-plugin 0.1.0" in line and "plug-in" in line
    trained = runner.invoke(
        app, ["train", "--env", "toy-line?n=4", "--preset", "smoke", "--set", "budget.updates=2"]
    )
    assert trained.exit_code == 0, trained.output
    assert fake_backend.seen[-1].env == "toy-line?n=4"


def test_cli_names_an_unknown_environment_in_one_line(runner, workdir) -> None:
    result = runner.invoke(app, ["train", "--env", "toy-line"])
    assert result.exit_code == 2
    assert "unknown environment 'toy-line'" in result.output
    assert "gym:ENV_ID" in result.output
