"""The rows of ``opeb presets list`` and ``opeb envs list``, and how they are printed.

Each listing is a list of plain dicts, printed one of three ways, none of which ever cuts a
name: ``--json`` prints the list as JSON; on a terminal a table whose cells are never cut (the
description wraps; where the terminal is too narrow, whole columns other than the name are left
out); in a pipe or a file, or on a terminal narrower than the longest name, plain aligned rows,
one per item, so that ``opeb presets list | grep -c -- -per-parameter`` counts them.
``presets show`` prints a config as YAML with every key's description (from
:mod:`opeb_cli.config`) as a comment above it.
"""

from __future__ import annotations

import json
from typing import Any

import yaml
from pydantic import BaseModel
from rich.console import Console
from rich.table import Table

import environments
import presets
from backends.core import count_parameters
from opeb_cli.config import policy_sizes_of
from opeb_cli.resolve import ConfigError, resolve_config

PRESET_COLUMNS = ("name", "env", "estimator", "n_theta", "budget", "description")
ENV_COLUMNS = ("name", "source", "obs_dim", "action_dim", "skill_dim", "description")
HEADERS = {"env": "environment", "n_theta": "|theta|"}
# Columns left out, in this order, where a terminal is too narrow for them (never the name).
DROP_ORDER = ("environment", "source", "budget", "|theta|", "estimator", "obs_dim", "action_dim")
MIN_DESCRIPTION = 20
GYM_ABOUT = "a Gymnasium task with Box spaces; options n, skill_dim, seed, action_noise"


def preset_rows() -> list[dict[str, Any]]:
    """One row per shipped preset: name, env, estimator, n_theta, updates, seconds, budget,
    description (``n_theta`` ``None`` where the preset cannot be resolved here)."""
    rows = []
    for name in presets.names():
        try:
            config = resolve_config(None, name, None, [], None, None)
        except ConfigError as error:  # e.g. a gym: preset without Gymnasium installed
            raw = presets.load(name)
            rows.append({
                "name": name, "env": str(raw.get("env", "")),
                "estimator": str(raw.get("estimator", "")), "n_theta": None, "updates": None,
                "seconds": None, "budget": "", "description": f"unavailable here: {error}",
            })
            continue
        env = environments.get_environment(config.env)
        budget = f"{config.budget.updates} updates"
        if config.budget.seconds is not None:
            budget += f" / {config.budget.seconds:g} s"
        rows.append({
            "name": name,
            "env": config.env,
            "estimator": config.estimator,
            "n_theta": count_parameters(policy_sizes_of(config, env)),
            "updates": config.budget.updates,
            "seconds": config.budget.seconds,
            "budget": budget,
            "description": config.description,
        })
    return rows


def env_rows() -> list[dict[str, Any]]:
    """One row per environment (built-in, plug-in, the Gymnasium adapter): name, source, sizes
    (``None`` where unknown) and description."""
    rows = []
    for row in environments.listing():
        entry: dict[str, Any] = {"name": row.name, "source": row.source}
        if row.name.startswith("gym:"):
            sizes = (None, None, None)
            about = GYM_ABOUT
        else:
            try:
                env = environments.get_environment(row.name)
            except environments.UnknownEnvironmentError as error:
                sizes, about = (None, None, None), f"cannot load: {error}"
            else:
                sizes = (env.obs_dim, env.action_dim, env.skill_dim)
                about = env.description
        entry.update(zip(("obs_dim", "action_dim", "skill_dim"), sizes))
        entry["description"] = about
        rows.append(entry)
    return rows


def print_rows(
    rows: list[dict[str, Any]], columns: tuple[str, ...], as_json: bool, console: Console
) -> None:
    """Print ``rows`` as JSON, as a terminal table, or as plain aligned rows (see above)."""
    if as_json:
        console.file.write(json.dumps(rows) + "\n")
        return
    cells = [[_cell(row.get(column)) for column in columns] for row in rows]
    headers = [HEADERS.get(column, column) for column in columns]
    longest = max((len(line[0]) for line in cells), default=0)
    if console.is_terminal and longest + 4 <= console.width:
        console.print(_table(headers, cells, console.width))
        return
    widths = [max(len(text) for text in [header, *column]) for header, column in
              zip(headers, zip(*cells))] if cells else [len(header) for header in headers]
    for line in [headers, *cells]:
        padded = [text.ljust(width) for text, width in zip(line[:-1], widths[:-1])]
        console.file.write("  ".join([*padded, line[-1]]).rstrip() + "\n")


def _table(headers: list[str], cells: list[list[str]], width: int) -> Table:
    """A rich table that never cuts a cell but the description's: the description wraps, and
    where the terminal is too narrow whole columns are left out (:data:`DROP_ORDER`), the name
    never."""
    columns = list(zip(*cells)) if cells else [()] * len(headers)
    natural = [max(len(text) for text in [header, *column]) for header, column in
               zip(headers, columns)]
    keep = list(range(len(headers) - 1))  # the description is added only if it has room

    def used(indices: list[int]) -> int:  # three characters of border and padding per column
        return sum(natural[index] for index in indices) + 3 * len(indices) + 1

    for header in DROP_ORDER:
        if used(keep) <= width:
            break
        if header in headers[1:-1]:
            keep.remove(headers.index(header))
    table = Table()
    for index in keep:
        table.add_column(headers[index], no_wrap=True, min_width=natural[index])
    description = width - used(keep) - 3 >= MIN_DESCRIPTION
    if description:
        table.add_column(headers[-1], overflow="fold")
    for line in cells:
        table.add_row(*[line[index] for index in keep], *([line[-1]] if description else []))
    return table


def _cell(value: Any) -> str:
    return "?" if value is None else str(value)


def commented_yaml(model: BaseModel) -> str:
    """``model`` as YAML, each key preceded by its field's description as a ``#`` comment."""
    return "\n".join(_commented(type(model), model.model_dump(mode="json"), 0)) + "\n"


def _commented(kind: type[BaseModel], data: dict[str, Any], indent: int) -> list[str]:
    lines = []
    pad = " " * indent
    for name, field in kind.model_fields.items():
        if field.description:
            lines.append(f"{pad}# {' '.join(field.description.split())}")
        section = field.annotation
        if isinstance(section, type) and issubclass(section, BaseModel):
            lines.append(f"{pad}{name}:")
            lines.extend(_commented(section, data[name], indent + 2))
            continue
        value = data[name]
        if isinstance(value, list):  # a list on one line: hidden: [32, 32]
            dumped = f"{name}: " + yaml.safe_dump(value, default_flow_style=True, width=10**6)
        else:
            dumped = yaml.safe_dump({name: value}, default_flow_style=False, width=10**6)
        lines.extend(pad + line for line in dumped.rstrip("\n").split("\n"))
    return lines
