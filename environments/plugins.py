"""Environments from outside opeb: environment specs, plug-in entry points and import paths.

An environment is named by a *spec*, ``BASE[?key=value&...]``. ``BASE`` is one of

- a built-in name (``four-rooms``; takes no options);
- ``gym:ENV_ID``, a Gymnasium environment run through :mod:`environments.gym_adapter`;
- the name of an entry point in the group ``opeb.environments`` that an installed package
  declares, e.g. in its ``pyproject.toml``::

      [project.entry-points."opeb.environments"]
      my-task = "my_package.tasks:make_task"

- ``package.module:attribute``, imported directly.

Importing a module runs its code, so an import path (and a Gymnasium id with a module part,
``gym:package.module:Env``) is imported only where the user asked for it: the CLI calls
:func:`allow_code` with the ``--env`` it was given and :func:`allow_all_code` for
``--trust-env``; every other spec (read from a checkpoint, ``config.yaml``, a ``--config`` file,
a run gathered by ``report --from``) that would import something raises
:class:`UntrustedEnvironmentError` before anything is imported. Built-in names and the entry
points of installed packages (which the user installed) need no permission.

An entry point or import path names either an :class:`~environments.base.Environment` or a
factory that returns one; the query's options are passed to the factory as keyword arguments,
each value read as YAML (``n=60`` is the integer 60, ``scale=0.5`` a float, ``flag=true`` a bool).
"""

from __future__ import annotations

import importlib
import re
import reprlib
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from environments import safe_yaml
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


class UntrustedEnvironmentError(EnvironmentSpecError):
    """A spec that would import code the user did not name on the command line."""


_allowed_bases: set[str] = set()
_allow_everything = False


def allow_code(spec: str) -> None:
    """Let the import path (or Gymnasium id) of ``spec`` be imported: the user named it."""
    global _allowed_bases
    _allowed_bases = {*_allowed_bases, parse_spec(spec).base}


def allow_all_code() -> None:
    """``--trust-env``: import whatever environment the files this process reads name."""
    global _allow_everything
    _allow_everything = True


def forget_allowed_code() -> None:
    """Back to importing nothing that was not allowed (for tests and long-lived processes)."""
    global _allowed_bases, _allow_everything
    _allowed_bases, _allow_everything = set(), False


def module_to_import(base: str) -> str | None:
    """The module that building ``base`` imports on its own say, or ``None``: an import path's
    module, a Gymnasium id's module part (``gym:module:Env``); not an installed entry point."""
    if base.startswith(GYM_PREFIX):
        env_id = base.removeprefix(GYM_PREFIX)
        return env_id.partition(":")[0] if ":" in env_id else None
    if not is_import_path(base) or any(source.name == base for source in plugin_sources()):
        return None
    return base.partition(":")[0]


def check_code_allowed(base: str, module: str) -> None:
    """Raise :class:`UntrustedEnvironmentError` unless importing ``module`` for ``base`` is
    allowed; called before anything is imported."""
    if _allow_everything or base in _allowed_bases:
        return
    raise UntrustedEnvironmentError(
        f"environment {reprlib.repr(base)} would import the Python module "
        f"{reprlib.repr(module)}, and it was not named with --env on the command line "
        "(it came from a checkpoint, config.yaml, a --config file or a gathered run); opeb runs "
        "code only where you ask: pass --env with it, or --trust-env if you trust that file"
    )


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
                f"environment {reprlib.repr(text)}: option {reprlib.repr(item)} is not key=value "
                f"(e.g. {reprlib.repr(base)}?n=60)"
            )
        try:
            options[key.strip()] = safe_yaml.load(value) if value else ""
        except safe_yaml.YamlError:
            options[key.strip()] = value
    if not base:
        raise EnvironmentSpecError(
            f"environment {reprlib.repr(text)} has no name before its options"
        )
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
