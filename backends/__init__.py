"""The learners: a shared array-API core and one package per backend, imported on demand.

``get_backend(name)`` imports a backend only when a command needs it, so the CLI's listing
commands work with neither JAX nor torch installed.
"""

from __future__ import annotations

import importlib

from backends.protocol import Backend

BACKENDS = ("jax", "torch")


class BackendUnavailableError(RuntimeError):
    """The named backend is unknown, or its framework is not installed."""


def get_backend(name: str) -> Backend:
    """Import and return the backend ``name`` (``jax`` or ``torch``)."""
    if name not in BACKENDS:
        raise BackendUnavailableError(
            f"unknown backend {name!r}; choose one of: {', '.join(BACKENDS)}"
        )
    try:
        module = importlib.import_module(f"backends.{name}")
    except ModuleNotFoundError as error:
        raise BackendUnavailableError(
            f"backend {name!r} needs {error.name!r}, which is not installed; "
            f"install it with: pip install -e '.[{name}]'"
        ) from None
    return module.BACKEND
