"""Environments from outside opeb: environment specs, plug-in entry points and import paths.

An environment is named by a *spec*, ``BASE[?key=value&...]``. ``BASE`` is one of

- a built-in name (``four-rooms``; takes no options);
- ``gym:ENV_ID``, a Gymnasium environment run through :mod:`environments.gym_adapter`;
- the name of an entry point in the group ``opeb.environments`` that an installed package
  declares, e.g. in its ``pyproject.toml``::

      [project.entry-points."opeb.environments"]
      my-task = "my_package.tasks:make_task"

- ``package.module:attribute``, imported directly.

An entry point or import path names either an :class:`~environments.base.Environment` or a
factory that returns one; the query's options are passed to the factory as keyword arguments,
each value read as YAML (``n=60`` is the integer 60, ``scale=0.5`` a float, ``flag=true`` a bool).
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from importlib import metadata
from typing import Any

import yaml

from environments.base import Environment

ENTRY_POINT_GROUP = "opeb.environments"
GYM_PREFIX = "gym:"
_IMPORT_PATH = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


class UnknownEnvironmentError(KeyError):
    """An environment name that is not registered and names no outside environment."""

    def __str__(self) -> str:
        return str(self.args[0])


class EnvironmentSpecError(UnknownEnvironmentError):
    """An environment spec opeb cannot build as asked: bad options, a failing plug-in."""


@dataclass(frozen=True)
class Spec:
    """A parsed environment spec: its base name and its options."""

    base: str
    options: dict[str, Any]

    def __str__(self) -> str:
        if not self.options:
            return self.base
        query = "&".join(f"{key}={_option_text(value)}" for key, value in self.options.items())
        return f"{self.base}?{query}"


@dataclass(frozen=True)
class PluginSource:
    """A plug-in environment an installed package declares: its name and where it comes from."""

    name: str
    target: str  # "module:attribute"
    distribution: str | None


def parse_spec(text: str) -> Spec:
    """``BASE?key=value&...`` as a :class:`Spec`; options keep the order they are given in."""
    base, _, query = text.partition("?")
    options: dict[str, Any] = {}
    for item in filter(None, query.split("&")):
        key, equals, value = item.partition("=")
        if not equals or not key.strip():
            raise EnvironmentSpecError(
                f"environment {text!r}: option {item!r} is not key=value (e.g. {base}?n=60)"
            )
        try:
            options[key.strip()] = yaml.safe_load(value) if value else ""
        except yaml.YAMLError:
            options[key.strip()] = value
    if not base:
        raise EnvironmentSpecError(f"environment {text!r} has no name before its options")
    return Spec(base, options)


def merge_specs(lower: str, upper: str) -> str:
    """``upper`` with the options of ``lower`` it does not set, when both name the same base.

    So ``--env gym:X`` keeps the ``?n=...`` a preset gives for ``gym:X``. Different bases:
    ``upper`` alone.
    """
    low, high = parse_spec(lower), parse_spec(upper)
    if low.base != high.base:
        return upper
    return str(Spec(high.base, {**low.options, **high.options}))


def plugin_sources() -> list[PluginSource]:
    """The entry points of the group ``opeb.environments`` on the current ``sys.path``."""
    found = []
    for point in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(point, "dist", None)
        dist_name = None if dist is None else f"{dist.metadata['Name']} {dist.version}"
        found.append(PluginSource(point.name, point.value, dist_name))
    return sorted(found, key=lambda source: source.name)


def is_import_path(base: str) -> bool:
    """Whether ``base`` reads as ``package.module:attribute``."""
    return bool(_IMPORT_PATH.match(base)) and not base.startswith(GYM_PREFIX)


def build_plugin(spec: Spec) -> Environment | None:
    """The environment of an entry point or import path ``spec.base``; ``None`` if it is neither."""
    target = next((s.target for s in plugin_sources() if s.name == spec.base), None)
    if target is None and not is_import_path(spec.base):
        return None
    target = target or spec.base
    module_name, _, attribute = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attribute.split("."):
            obj = getattr(obj, part)
    except ImportError as error:
        raise EnvironmentSpecError(
            f"environment {spec.base!r}: cannot import {module_name!r} ({error})"
        ) from None
    except AttributeError:
        raise EnvironmentSpecError(
            f"environment {spec.base!r}: module {module_name!r} has no {attribute!r}"
        ) from None
    if isinstance(obj, Environment):
        if spec.options:
            raise EnvironmentSpecError(
                f"environment {spec.base!r} takes no options (got {', '.join(spec.options)})"
            )
        return obj
    if not callable(obj):
        raise EnvironmentSpecError(
            f"environment {spec.base!r}: {target} is neither an Environment nor a factory"
        )
    try:
        env = obj(**spec.options)
    except TypeError as error:
        raise EnvironmentSpecError(
            f"environment {spec.base!r}: its factory {target} refused the options "
            f"{dict(spec.options)} ({error})"
        ) from None
    if not isinstance(env, Environment):
        raise EnvironmentSpecError(
            f"environment {spec.base!r}: factory {target} returned {type(env).__name__}, "
            "not an environments.Environment"
        )
    return env


def _option_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)
