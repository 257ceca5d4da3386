"""Config resolution: defaults < preset < ``--config`` file < ``--set`` overrides < explicit flags.

The explicit flags are ``--env``, ``--seed``, ``--backend`` and ``--algo``.

Every problem (unknown key, wrong type, out-of-range value, unknown preset or environment,
unreadable file) becomes a :class:`ConfigError` whose message is one line naming the key path,
the problem and, where there is a closed set, the valid choices.
"""

from __future__ import annotations

import reprlib
import stat
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

import environments
import presets
from environments import plugins, safe_yaml
from opeb_cli.config import Config, others_settings


class ConfigError(ValueError):
    """A training configuration that cannot be built from the user's input."""


# How the user's input is quoted in a message: long values and deep structures cut short.
_QUOTE = reprlib.Repr()
_QUOTE.maxlevel, _QUOTE.maxstring, _QUOTE.maxother = 3, 60, 60
_QUOTE.maxlist = _QUOTE.maxtuple = _QUOTE.maxdict = _QUOTE.maxset = 6


def quote(value: Any) -> str:
    """``repr(value)``, cut to a few dozen characters however large ``value`` is."""
    return _QUOTE.repr(value)


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``override``, recursing where both sides hold a mapping."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def parse_sets(sets: list[str]) -> dict[str, Any]:
    """Turn ``["a.b=1", ...]`` into a nested mapping; each value is read as YAML (safe_yaml)."""
    layer: dict[str, Any] = {}
    for item in sets:
        key, equals, text = item.partition("=")
        parts = key.strip().split(".")
        if not equals or not all(parts):
            raise ConfigError(f"--set {quote(item)}: expected key.path=value, e.g. reward.batch=64")
        try:
            value = safe_yaml.load(text)
        except safe_yaml.YamlError as error:
            raise ConfigError(f"--set {quote(item)}: the value is refused: {error}") from None
        for part in reversed(parts):
            value = {part: value}
        layer = deep_merge(layer, value)
    return layer


def read_config_file(path: Path) -> dict[str, Any]:
    """The mapping in a YAML config file (empty file: no settings).

    Only a regular file of at most ``safe_yaml.MAX_TEXT`` bytes is read (a device such as
    ``/dev/zero`` never ends), through :func:`environments.safe_yaml.load`.
    """
    where = f"config file {str(path)!r}"
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"{where} does not exist") from None
    except OSError as error:
        raise ConfigError(f"{where} cannot be read: {error.strerror or error}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(f"{where} is not a regular file")
    if info.st_size > safe_yaml.MAX_TEXT:
        raise ConfigError(
            f"{where} is {info.st_size:,} bytes; a config file holds at most {safe_yaml.MAX_TEXT:,}"
        )
    try:
        with path.open("r", encoding="utf-8") as stream:
            text = stream.read(safe_yaml.MAX_TEXT + 1)
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{where} cannot be read: {error}") from None
    try:
        data = safe_yaml.load(text)
    except safe_yaml.YamlError as error:
        verdict = "" if str(error).startswith("not valid YAML") else "refused: "
        raise ConfigError(f"{where} is {verdict}{error}") from None
    return _mapping(data, where)


def resolve_config(
    env: str | None,
    preset: str | None,
    config_file: Path | None,
    sets: list[str],
    seed: int | None,
    backend: str | None,
    algo: str | None = None,
) -> Config:
    """Build and validate the training config from every layer of user input.

    Without ``preset``, the preset named after the chosen environment is used if there is one.
    """
    file_layer = read_config_file(config_file) if config_file is not None else {}
    set_layer = parse_sets(sets)
    if preset is None:
        chosen_env = env or set_layer.get("env") or file_layer.get("env") or Config().env
        preset = default_preset(chosen_env)
    try:
        preset_layer = _mapping(presets.load(preset), f"preset {preset!r}") if preset else {}
    except presets.UnknownPresetError as error:
        raise ConfigError(str(error)) from None
    flags = {
        key: value
        for key, value in (("env", env), ("seed", seed), ("backend", backend), ("algo", algo))
        if value is not None
    }
    below = set_layer.get("env") or file_layer.get("env") or preset_layer.get("env")
    if env is not None and isinstance(below, str):  # --env gym:X keeps the preset's ?n=... of X
        flags["env"] = _merge_env(below, env)
    merged: dict[str, Any] = {}
    for layer in (preset_layer, file_layer, set_layer, flags):
        merged = deep_merge(merged, layer)
    try:
        config = Config.model_validate(merged)
    except ValidationError as error:
        raise ConfigError(describe_validation_error(error)) from None
    check_paper_settings(config, merged)
    try:
        config = config.model_copy(update={"env": environments.canonical(config.env)})
        environments.get_environment(config.env)
    except environments.UnknownEnvironmentError as error:
        raise ConfigError(str(error)) from None
    return config


def check_paper_settings(config: Config, merged: dict[str, Any]) -> None:
    """Refuse (one line) ``estimator: paper`` given with a setting only another estimator reads."""
    if config.estimator != "paper":
        return
    foreign = others_settings(merged, config)
    if foreign:
        key, owner = foreign[0]
        more = f" (and {len(foreign) - 1} more)" if len(foreign) > 1 else ""
        raise ConfigError(
            f"config key {key!r} is read only by the {owner} estimator, not by estimator paper"
            f"{more}; drop it, or start from a *-paper preset"
        )


def default_preset(env: str) -> str | None:
    """The preset of environment ``env``: the one named after it, else the one whose ``env``
    names the same environment (its ``?options`` aside) and is not a ``-per-parameter`` or
    ``-paper`` variant."""
    if env in presets.names():
        return env
    base = _env_base(env)
    for name in presets.names():
        raw = presets.load(name)
        other = raw.get("env") if isinstance(raw, dict) else None
        variant = name.endswith("-per-parameter") or name.endswith("-paper")
        if not variant and isinstance(other, str):
            if base is not None and _env_base(other) == base:
                return name
    return None


def _env_base(env: str) -> str | None:
    try:
        return plugins.parse_spec(env).base
    except plugins.UnknownEnvironmentError:
        return None


def _merge_env(below: str, env: str) -> str:
    try:
        return plugins.merge_specs(below, env)
    except plugins.UnknownEnvironmentError as error:
        raise ConfigError(str(error)) from None


def describe_validation_error(error: ValidationError) -> str:
    """One line for the first problem of a validation error (and how many more there are)."""
    problems = error.errors()
    first = problems[0]
    loc = [str(part) for part in first["loc"]]
    path = ".".join(loc)
    if first["type"] == "extra_forbidden":
        parent = ".".join(loc[:-1])
        where = f" of {parent!r}" if parent else ""
        valid = ", ".join(_fields_at(Config, loc[:-1]))
        message = f"unknown config key {quote(path)}; valid keys{where}: {valid}"
    elif first["type"] == "value_error":  # a validator's own message says what it got
        problem = first["msg"].removeprefix("Value error, ")
        message = f"config key {quote(path)}: {problem}" if path else f"config: {problem}"
    else:
        message = f"config key {quote(path)}: {first['msg']} (got {quote(first['input'])})"
    more = len(problems) - 1
    return message + (f" (and {more} more problem{'s' if more > 1 else ''})" if more else "")


def _fields_at(model: type[BaseModel], loc: list[str]) -> list[str]:
    for part in loc:
        annotation = model.model_fields[part].annotation
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return []
        model = annotation
    return sorted(model.model_fields)


def _mapping(data: Any, source: str) -> dict[str, Any]:
    if data is None:
        return {}
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise ConfigError(f"{source} must hold a YAML mapping of config keys, not a {kind}")
    return data
