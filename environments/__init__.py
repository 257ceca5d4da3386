"""The environments opeb learns in: a registry from name (a spec) to :class:`Environment`.

Each built-in environment is a pure array-API function of an open-loop action and its noise (see
``../shared/docs/environments.md``); nothing here imports JAX, torch or Gymnasium. Beyond the
built-in names, :func:`get_environment` builds ``gym:ENV_ID[?options]`` through the Gymnasium
adapter and plug-ins (entry points of the group ``opeb.environments``, or
``package.module:factory``) through :mod:`environments.plugins`; each spec is built once per
process. An import path is imported only once :func:`allow_code` (the CLI's ``--env``) or
:func:`allow_all_code` (``--trust-env``) allowed it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata

from environments import plugins
from environments.base import Environment, NoiseSpec, NonFiniteActionError
from environments.four_rooms import FOUR_ROOMS
from environments.four_rooms_pick_place import FOUR_ROOMS_PICK_PLACE
from environments.plugins import (
    GYM_PREFIX,
    EnvironmentSpecError,
    UnknownEnvironmentError,
    UntrustedEnvironmentError,
    allow_all_code,
    allow_code,
    forget_allowed_code,
    parse_spec,
    plugin_sources,
)
from environments.qr_nav import QR_NAV
from environments.qr_pick_place import QR_PICK_PLACE

_REGISTRY: dict[str, Environment] = {
    env.name: env for env in (FOUR_ROOMS, FOUR_ROOMS_PICK_PLACE, QR_NAV, QR_PICK_PLACE)
}


@dataclass(frozen=True)
class Listing:
    """One row of ``opeb envs list``: a name and where the environment comes from."""

    name: str
    source: str


def names() -> list[str]:
    """The built-in environment names, sorted."""
    return sorted(_REGISTRY)


def listing() -> list[Listing]:
    """The built-in environments, the installed plug-ins and the Gymnasium adapter."""
    rows = [Listing(name, "built-in") for name in names()]
    for source in plugin_sources():
        origin = source.distribution or "unknown package"
        rows.append(Listing(source.name, f"plug-in {source.target} from {origin}"))
    try:
        gym = f"gymnasium {metadata.version('gymnasium')}"
    except metadata.PackageNotFoundError:
        gym = "needs: pip install 'gymnasium>=1.0'"
    rows.append(Listing(f"{GYM_PREFIX}ENV_ID", f"Gymnasium adapter ({gym})"))
    return rows


def get_environment(name: str) -> Environment:
    """The environment named by the spec ``name``; a clear error naming the choices otherwise.

    Raises :class:`UnknownEnvironmentError` for a name that is nothing opeb knows, and its
    subclass :class:`~environments.plugins.EnvironmentSpecError` for one it cannot build as asked
    (bad options, Gymnasium missing, a plug-in that fails to import).
    """
    if name in _REGISTRY:
        return _REGISTRY[name]
    spec = parse_spec(name)
    module = plugins.module_to_import(spec.base)
    if module is not None:  # checked on every call: a built spec is cached, its permission not
        plugins.check_code_allowed(spec.base, module)
    return _build(str(spec))


def canonical(name: str) -> str:
    """The spec ``name`` written the way opeb records it (options as ``?k=v&...``)."""
    return name if name in _REGISTRY else str(parse_spec(name))


@lru_cache(maxsize=32)
def _build(name: str) -> Environment:
    from environments import plugins

    spec = parse_spec(name)
    if spec.base in _REGISTRY:
        raise EnvironmentSpecError(f"environment {spec.base!r} takes no options")
    if spec.base.startswith(GYM_PREFIX):
        from environments.gym_adapter import make_gym_environment

        return make_gym_environment(spec)
    env = plugins.build_plugin(spec)
    if env is None:
        plugged = [source.name for source in plugin_sources()]
        choices = ", ".join([*names(), *plugged, f"{GYM_PREFIX}ENV_ID", "package.module:factory"])
        raise UnknownEnvironmentError(f"unknown environment {name!r}; choose one of: {choices}")
    return env


__all__ = [
    "Environment",
    "EnvironmentSpecError",
    "Listing",
    "NoiseSpec",
    "NonFiniteActionError",
    "UnknownEnvironmentError",
    "UntrustedEnvironmentError",
    "allow_all_code",
    "allow_code",
    "canonical",
    "forget_allowed_code",
    "get_environment",
    "listing",
    "names",
]
