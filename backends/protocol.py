"""The contract between the CLI and a backend: what a learner must do, and the hooks it gets.

A backend trains from a validated :class:`~opeb_cli.config.Config`; it reports through
:class:`TrainingHooks` (metrics, checkpoints, quick independent evaluations, stop requests) and
never writes files itself. State crosses the boundary as flat named NumPy arrays, the layout of
``run.ckpt`` (see :mod:`opeb_cli.checkpoint`), so a checkpoint is independent of the framework.
A backend that can continue a run takes ``resume``: a checkpoint's arrays and counters.

Both backends split the per-parameter copies over devices or processes the same way
(:func:`copy_blocks`: contiguous blocks of equal size, the last padded), so ``opeb devices`` can
say how a run would be split without importing a framework.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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

    def quick_eval(
        self, arrays: dict[str, np.ndarray], fit: str | None = None
    ) -> dict[str, float]:
        """A quick independent ``I^V`` of the skillset in ``arrays`` on a small fresh sample, by
        the posterior fit ``fit`` (``None``: ``logging.quick_eval_fit``)."""

    def should_stop(self) -> bool:
        """True when the user asked training to stop (Ctrl-C) or the time budget ran out."""


@dataclass(frozen=True)
class ResumeState:
    """What a backend continues from: a checkpoint's named arrays (``state.*`` included) and its
    counters (``updates``, ``skills_executed``, ``primitive_steps``, ``train_seconds``)."""

    arrays: dict[str, np.ndarray]
    counters: dict[str, Any] = field(default_factory=dict)


class Backend(Protocol):
    """A learner implementation (``backends.jax.BACKEND``, later ``backends.torch.BACKEND``)."""

    name: str

    def check(self) -> None:
        """Raise :class:`~backends.BackendUnavailableError` when this process cannot train here
        (a device setting that names a device the machine lacks); called before anything is
        written."""

    def train(
        self, config: Config, hooks: TrainingHooks, resume: ResumeState | None = None
    ) -> dict[str, Any]:
        """Train a skillset, from scratch or from ``resume``; return the final counters.

        Resuming restores every parameter, optimiser state, the replay buffer, the random state
        and the counters, so the run continues exactly as if it had not stopped; a checkpoint
        without the full state raises :class:`~opeb_cli.checkpoint.CheckpointError`.
        """


def padded_copies(count: int, parts: int) -> int:
    """``count`` copies rounded up to a multiple of ``parts`` (devices or processes)."""
    return -(-count // parts) * parts


def copy_blocks(count: int, parts: int) -> list[tuple[int, int]]:
    """The copies ``[start, stop)`` each of ``parts`` computes: contiguous blocks of
    ``ceil(count / parts)``; the last blocks are short (or empty), and padded to that size with
    copies whose results are dropped."""
    block = padded_copies(count, parts) // parts
    return [(min(count, i * block), min(count, (i + 1) * block)) for i in range(parts)]
