"""The torch backend: pure steps (``torch.func`` gradients, optax-rule optimisers), compiled whole.

The same learner as ``backends/jax/`` over the same shared core (:mod:`backends.core`): both
estimators (the parameter-specific copies as batched matmuls over stacked weights), the same
config, metrics and checkpoint layout. Importing this package imports torch, so
:func:`backends.get_backend` can say when it is missing.
"""

from __future__ import annotations

from typing import Any

import torch  # noqa: F401  (fails early, with the missing module's name, when torch is absent)

from backends.protocol import ResumeState
from opeb_cli.config import Config


class TorchBackend:
    """The torch implementation of the :class:`backends.protocol.Backend` protocol."""

    name = "torch"

    def check(self) -> None:
        """Refuse an ``OPEB_TORCH_DEVICE`` this machine does not have."""
        from backends.torch.runtime import training_device

        training_device()

    def train(
        self, config: Config, hooks: Any, resume: ResumeState | None = None
    ) -> dict[str, Any]:
        from backends.torch.learner import train

        return train(config, hooks, resume)


BACKEND = TorchBackend()
