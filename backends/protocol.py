"""The contract between the CLI and a backend: what a learner must do, and the hooks it gets.

A backend trains from a validated :class:`~opeb_cli.config.Config`; it reports through
:class:`TrainingHooks` (metrics, checkpoints, quick independent evaluations, stop requests) and
never writes files itself. State crosses the boundary as flat named NumPy arrays, the layout of
``run.ckpt`` (see :mod:`opeb_cli.skillset`), so a checkpoint is independent of the framework.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from opeb_cli.config import Config


class TrainingHooks(Protocol):
    """What the host side offers a training loop."""

    def record(self, metrics: dict[str, Any]) -> None:
        """Store one metrics record (a line of ``metrics.jsonl``) and update the progress view."""

    def checkpoint(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        """Write ``run.ckpt`` from the learner's named arrays and counters."""

    def quick_eval(self, arrays: dict[str, np.ndarray]) -> dict[str, float]:
        """A quick independent ``I^V`` of the skillset in ``arrays`` on a small fresh sample."""

    def should_stop(self) -> bool:
        """True when the user asked training to stop (Ctrl-C) or the time budget ran out."""


class Backend(Protocol):
    """A learner implementation (``backends.jax.BACKEND``, later ``backends.torch.BACKEND``)."""

    name: str

    def train(self, config: Config, hooks: TrainingHooks) -> dict[str, Any]:
        """Train a skillset; return the final counters (updates, skills_executed, ...)."""
