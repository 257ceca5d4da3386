"""A checkpoint's skillset with its policy run on a backend's arrays (``opeb viz --backend``).

:class:`opeb_cli.skillset.Skillset` computes the greedy actions with NumPy through the shared
array-API core (:func:`backends.core.policy_actions`). :func:`on_backend` returns the same
skillset with those actions computed by the same core on JAX or torch arrays, so a figure can be
drawn with the framework the user names and a checkpoint's policy checked under either backend.
Importing this module imports neither framework.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

from backends import BACKENDS, BackendUnavailableError, core
from opeb_cli.config import policy_start_input
from opeb_cli.skillset import Skillset


def array_converter(backend: str) -> Callable[[np.ndarray], Any]:
    """The function turning a float32 NumPy array into an array of ``backend``."""
    if backend not in BACKENDS:
        raise BackendUnavailableError(
            f"unknown backend {backend!r}; choose one of: {', '.join(BACKENDS)}"
        )
    framework = "jax.numpy" if backend == "jax" else "torch"
    try:
        module = importlib.import_module(framework)
    except ModuleNotFoundError as error:
        raise BackendUnavailableError(
            f"backend {backend!r} needs {error.name!r}, which is not installed; "
            f"install it with: pip install -e '.[{backend}]'"
        ) from None
    if backend == "torch":
        return lambda array: module.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
    return lambda array: module.asarray(array, dtype=module.float32)


@dataclasses.dataclass
class BackendSkillset(Skillset):
    """A :class:`Skillset` whose policy runs on ``backend``'s arrays."""

    backend: str = "jax"

    def actions(self, z: np.ndarray) -> np.ndarray:
        """The greedy open-loop actions of skills ``z`` ``[n, d]``, computed by ``backend``."""
        to = array_converter(self.backend)
        actions = core.policy_actions(
            to(self.theta),
            self.sizes,
            to(np.asarray(policy_start_input(self.env), dtype=np.float32)),
            to(z),
            to(self.env.action_low),
            to(self.env.action_high),
            self.config.policy.activation,
        )
        return np.asarray(actions, dtype=np.float32)


def on_backend(skillset: Skillset, backend: str) -> BackendSkillset:
    """``skillset`` with its policy run by ``backend`` (checked to be installed)."""
    array_converter(backend)
    fields = {field.name: getattr(skillset, field.name) for field in dataclasses.fields(skillset)}
    return BackendSkillset(**fields, backend=backend)
