"""``presets list`` and ``envs list`` never cut a name; ``--json``; ``presets show``'s comments."""

from __future__ import annotations

import io
import json

import pytest
import yaml
from pydantic import BaseModel
from rich.console import Console

import environments
import presets
from opeb_cli import listing
from opeb_cli.app import app
from opeb_cli.config import Config
from opeb_cli.resolve import resolve_config

ENV_NAMES = [row.name for row in environments.listing()]


def test_presets_list_in_a_pipe_is_one_whole_row_per_preset(runner) -> None:
    result = runner.invoke(app, ["presets", "list"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert [line.split()[0] for line in lines[1:]] == presets.names()
    per_parameter = [name for name in presets.names() if name.endswith("-per-parameter")]
    assert len(per_parameter) >= 4
    assert sum("-per-parameter" in line for line in lines) == len(per_parameter)
    assert "…" not in result.stdout


def test_envs_list_in_a_pipe_is_one_whole_row_per_environment(runner) -> None:
    result = runner.invoke(app, ["envs", "list"], env={"COLUMNS": "40"})
    assert result.exit_code == 0, result.output
    assert [line.split()[0] for line in result.stdout.splitlines()[1:]] == ENV_NAMES


@pytest.mark.parametrize(("command", "names"), [("presets", presets.names()), ("envs", ENV_NAMES)])
def test_list_json_is_a_list_with_every_name_whole(runner, command: str, names: list[str]) -> None:
    result = runner.invoke(app, [command, "list", "--json"], env={"COLUMNS": "20"})
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert isinstance(rows, list) and [row["name"] for row in rows] == names
    if command == "presets":
        smoke = next(row for row in rows if row["name"] == "smoke")
        assert smoke["updates"] == Config.model_validate(presets.load("smoke")).budget.updates
        assert smoke["n_theta"] == 250 and smoke["estimator"] == "pathwise"
    else:
        four_rooms = next(row for row in rows if row["name"] == "four-rooms")
        assert (four_rooms["obs_dim"], four_rooms["action_dim"], four_rooms["skill_dim"]) == (
            2, 10, 2)


@pytest.mark.parametrize("width", [30, 40, 60, 80, 100, 120, 200])
@pytest.mark.parametrize("which", ["presets", "envs"])
def test_a_terminal_table_never_cuts_a_name(width: int, which: str) -> None:
    rows, columns = (
        (listing.preset_rows(), listing.PRESET_COLUMNS) if which == "presets"
        else (listing.env_rows(), listing.ENV_COLUMNS)
    )
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=width, color_system=None)
    listing.print_rows(rows, columns, False, console)
    text = out.getvalue()
    for row in rows:
        assert row["name"] in text, (width, row["name"])
    assert "…" not in text
    longest = max(len(row["name"]) for row in rows)
    if longest + 4 <= width:  # a table: nothing wider than the terminal
        assert max(len(line) for line in text.splitlines()) <= width
    if width >= 200:
        assert "description" in text


def descriptions(model: type[BaseModel]) -> list[str]:
    """Every key's description, depth first; a key without one fails here."""
    found = []
    for name, field in model.model_fields.items():
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            found += descriptions(field.annotation)
        else:
            assert field.description, f"{model.__name__}.{name} has no description"
            found.append(" ".join(field.description.split()))
    return found


@pytest.mark.parametrize("name", ["smoke", "qr-nav-per-parameter"])
def test_presets_show_comments_every_key_and_still_parses(runner, name: str) -> None:
    result = runner.invoke(app, ["presets", "show", name])
    assert result.exit_code == 0, result.output
    assert Config.model_validate(yaml.safe_load(result.stdout)) == resolve_config(
        None, name, None, [], None, None
    )
    comments = [line.strip()[2:] for line in result.stdout.splitlines()
                if line.strip().startswith("# ")]
    expected = descriptions(Config)
    assert len(expected) > 70 and comments == expected
    lines = result.stdout.splitlines()
    hidden = lines.index("  # Hidden widths of the skill-conditioned policy pi.")
    widths = resolve_config(None, name, None, [], None, None).policy.hidden
    assert lines[hidden + 1] == f"  hidden: [{', '.join(map(str, widths))}]"
