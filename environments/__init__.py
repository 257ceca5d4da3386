"""The environments opeb learns in: a registry from name to :class:`Environment`.

Each environment is a pure array-API function of an open-loop action and its noise (see
``../shared/docs/environments.md``); nothing here imports JAX or torch.
"""

from __future__ import annotations

from environments.base import Environment, NoiseSpec, NonFiniteActionError
from environments.four_rooms import FOUR_ROOMS
from environments.four_rooms_pick_place import FOUR_ROOMS_PICK_PLACE
from environments.qr_nav import QR_NAV
from environments.qr_pick_place import QR_PICK_PLACE

_REGISTRY: dict[str, Environment] = {
    env.name: env for env in (FOUR_ROOMS, FOUR_ROOMS_PICK_PLACE, QR_NAV, QR_PICK_PLACE)
}


class UnknownEnvironmentError(KeyError):
    """Raised for an environment name that is not registered."""

    def __str__(self) -> str:
        return str(self.args[0])


def names() -> list[str]:
    """The registered environment names, sorted."""
    return sorted(_REGISTRY)


def get_environment(name: str) -> Environment:
    """The environment registered as ``name``; a clear error naming the valid choices otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownEnvironmentError(
            f"unknown environment {name!r}; choose one of: {', '.join(names())}"
        ) from None


__all__ = [
    "Environment",
    "NoiseSpec",
    "NonFiniteActionError",
    "UnknownEnvironmentError",
    "get_environment",
    "names",
]
