"""What every environment is: an open-loop action and explicit noise in, a terminal observation out.

An :class:`Environment` bundles the sizes, bounds and start state of a task with its pure
``rollout(a, noise)`` function. ``rollout`` is written against the array API (the namespace of
its inputs), so one definition runs on NumPy, JAX and torch arrays, under ``jax.jit`` too.
Randomness is never drawn inside: :meth:`Environment.sample_noise` draws it with the caller's
NumPy generator, and backends may draw the same shapes with their own generators.

An environment that wraps an outside simulator (the Gymnasium adapter) sets ``host_only``: its
``rollout`` takes any array type but runs on the host with NumPy, so backends call it outside
``jit``; it still returns arrays of its input's kind, and its noise still decides its ``s_n``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np


class NonFiniteActionError(ValueError):
    """An action handed to an environment holds NaN or infinity."""


@dataclass(frozen=True)
class NoiseSpec:
    """One noise input of an environment, per skill.

    ``kind`` is ``"normal"`` (standard normal), ``"uniform"`` (uniform in [0, 1)) or
    ``"integers"`` (uniform integers in ``[0, high)``).
    """

    shape: tuple[int, ...]
    kind: Literal["normal", "uniform", "integers"]
    high: int | None = None


@dataclass(frozen=True)
class Environment:
    """A stochastic task from one start state, executed one open-loop skill action at a time."""

    name: str
    description: str
    n_steps: int
    primitive_low: tuple[float, ...]
    primitive_high: tuple[float, ...]
    obs_dim: int
    skill_dim: int
    truth_dim: int
    s0: tuple[float, ...]
    truth_s0: tuple[float, ...]
    noise: dict[str, NoiseSpec]
    rollout: Callable[[Any, dict[str, Any]], tuple[Any, Any]] = field(repr=False)
    truth_labels: tuple[str, ...] = ()
    image_shape: tuple[int, int, int] | None = None  # (rows, cols, channels) of an image s_n
    truth_half_width: float | None = None  # every truth coordinate lies in [-w, w] (figures)
    truth_parts: tuple[str, ...] = ()  # names of the truth's (x, y) pairs: ("agent", "object")
    # per-coordinate bounds (low, high) of the truth, for figures of unequal axes (a Box space's)
    truth_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    host_only: bool = False  # rollout runs on the host (NumPy), never under jit

    @property
    def primitive_dim(self) -> int:
        return len(self.primitive_low)

    @property
    def action_dim(self) -> int:
        return self.n_steps * self.primitive_dim

    @property
    def action_low(self) -> np.ndarray:
        """Lower bound of every entry of the open-loop action, shape ``[action_dim]``."""
        return np.tile(np.asarray(self.primitive_low, dtype=np.float32), self.n_steps)

    @property
    def action_high(self) -> np.ndarray:
        """Upper bound of every entry of the open-loop action, shape ``[action_dim]``."""
        return np.tile(np.asarray(self.primitive_high, dtype=np.float32), self.n_steps)

    def sample_noise(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        """Draw the noise for ``batch`` skills with a NumPy generator."""
        out: dict[str, np.ndarray] = {}
        for name, spec in self.noise.items():
            shape = (batch, *spec.shape)
            if spec.kind == "normal":
                out[name] = rng.standard_normal(shape, dtype=np.float32)
            elif spec.kind == "uniform":
                out[name] = rng.random(shape, dtype=np.float32)
            else:
                out[name] = rng.integers(0, spec.high, size=shape, dtype=np.int32)
        return out

    def execute(self, a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
        """Execute open-loop actions ``a`` ``[batch, action_dim]``; return ``(s_n, truth)``.

        ``s_n`` is ``[batch, obs_dim]`` and ``truth`` ``[batch, truth_dim]``. Actions outside the
        bounds are clipped. Pure: call :meth:`validate_actions` first on untrusted input.
        """
        observations, truths = self.rollout(a, noise)
        return observations[:, -1, :], truths[:, -1, :]

    def validate_actions(self, a: np.ndarray) -> np.ndarray:
        """Check shape and finiteness of host-side actions; return them as float32."""
        a = np.asarray(a, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != self.action_dim:
            raise ValueError(
                f"{self.name}: actions must have shape [batch, {self.action_dim}], got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            bad = int(np.sum(~np.all(np.isfinite(a), axis=1)))
            raise NonFiniteActionError(
                f"{self.name}: {bad} of {a.shape[0]} actions hold NaN or infinity"
            )
        return a
