"""The JAX backend: parameter pytrees, ``jax.vmap`` over parameter-specific copies, optax."""

from __future__ import annotations

from typing import Any

from backends.jax.learner import train as _train
from backends.protocol import ResumeState
from opeb_cli.config import Config


class JaxBackend:
    """The JAX implementation of the :class:`backends.protocol.Backend` protocol."""

    name = "jax"

    def check(self) -> None:
        """Nothing to check: JAX trains on its default devices."""

    def train(
        self, config: Config, hooks: Any, resume: ResumeState | None = None
    ) -> dict[str, Any]:
        if config.algo != "opeb":
            from backends.jax.baselines import train as train_baseline

            return train_baseline(config, hooks, resume)
        return _train(config, hooks, resume)


BACKEND = JaxBackend()
