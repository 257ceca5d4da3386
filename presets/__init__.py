"""The shipped presets: one YAML file per preset, each a partial training config.

A preset sets any subset of :class:`~opeb_cli.config.Config` fields; the defaults fill the rest.
The files live inside this package and are read with :mod:`importlib.resources`, so they work
from an installed wheel as well as from a checkout.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

from environments import safe_yaml


class UnknownPresetError(KeyError):
    """A preset name that no shipped YAML file carries."""

    def __str__(self) -> str:
        return str(self.args[0])


def names() -> list[str]:
    """The shipped preset names, sorted."""
    return sorted(
        entry.name.removesuffix(".yaml")
        for entry in resources.files(__name__).iterdir()
        if entry.name.endswith(".yaml")
    )


def load(name: str) -> dict[str, Any]:
    """The raw YAML mapping of preset ``name``."""
    if name not in names():
        raise UnknownPresetError(f"unknown preset {name!r}; choose one of: {', '.join(names())}")
    return safe_yaml.load(resources.files(__name__).joinpath(f"{name}.yaml").read_text("utf-8"))
