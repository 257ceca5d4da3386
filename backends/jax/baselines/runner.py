"""The baselines' host loop: one jitted update (its rollouts included) at a time, through the hooks.

A baseline is an :class:`Algorithm`: a state initialiser (which may execute a first batch of skills
to standardise observations) and a pure update ``(state, key) -> (state, metrics)`` that executes
its own skills in the environment's jitted function. The runner counts every skill executed
(``skills_executed``, and ``primitive_steps`` = skills x the environment's steps), checks that
every metric and state entry is finite before accepting an update, records metrics, runs the
quick independent evaluation and writes checkpoints as OPEB's learner does, and resumes a run
exactly from a checkpoint's full state (named as :mod:`backends.jax.state` names OPEB's).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from backends.jax import state as state_io
from backends.jax.learner import key_from_checkpoint
from backends.loop import restore_counters, run_loop
from backends.protocol import ResumeState, TrainingHooks
from environments import Environment, get_environment
from opeb_cli.checkpoint import RNG_KEY
from opeb_cli.config import Config


class NonFiniteTrainingError(FloatingPointError):
    """A metric, parameter or the policy's actions became NaN or infinite."""


@dataclass(frozen=True)
class Algorithm:
    """A baseline as pure functions.

    ``init(key) -> (state, skills executed)``; ``update(state, key) -> (state, metrics)``, whose
    metrics include ``actions_finite`` (1.0 when every executed action was finite);
    ``skills_per_update`` skills are executed by each update; ``n_theta`` is the policy's size.
    """

    init: Callable[[jax.Array], tuple[dict, int]]
    update: Callable[[dict, jax.Array], tuple[dict, dict]]
    skills_per_update: int
    n_theta: int


class BaselineLearner:
    """One training run of a baseline: its state, random key and counters."""

    def __init__(self, config: Config, algorithm: Algorithm) -> None:
        self.config = config
        self.env: Environment = get_environment(config.env)
        self.algorithm = algorithm
        self.key = jax.random.PRNGKey(config.seed)
        self.state, executed = algorithm.init(self._next_key())
        self.counters: dict[str, Any] = {
            "updates": 0,
            "skills_executed": executed,
            "primitive_steps": executed * self.env.n_steps,
            "train_seconds": 0.0,
            "devices": f"{len(jax.devices())} x {jax.devices()[0].platform}",
        }
        self._finite_names, self._all_finite = state_io.make_finite_check(self.state)
        self._update = jax.jit(algorithm.update)

    @property
    def n_theta(self) -> int:
        return self.algorithm.n_theta

    def _next_key(self) -> jax.Array:
        self.key, key = jax.random.split(self.key)
        return key

    def restore(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        """Continue from a checkpoint's arrays and counters (raises ``CheckpointError``)."""
        self.state = state_io.arrays_to_state(self.state, arrays)
        key, _ = key_from_checkpoint(arrays.get(RNG_KEY))
        self.key = jnp.asarray(key)
        restore_counters(self.counters, counters)

    def step(self) -> dict[str, float]:
        """One update (its rollouts included); returns its metrics, or raises on non-finite."""
        started = time.perf_counter()
        state, metrics = self._update(self.state, self._next_key())
        metrics = {name: float(value) for name, value in metrics.items()}
        update = self.counters["updates"] + 1
        if metrics.pop("actions_finite", 1.0) < 1.0:
            raise NonFiniteTrainingError(f"update {update}: the policy's actions are not finite")
        for name, value in metrics.items():
            if not np.isfinite(value):
                raise NonFiniteTrainingError(f"update {update}: {name} became {value}")
        finite = np.asarray(self._all_finite(state))
        if not finite.all():
            name = self._finite_names[int(np.argmin(finite))]
            raise NonFiniteTrainingError(f"update {update}: {name} became NaN or infinite")
        self.state = state
        executed = self.algorithm.skills_per_update
        self.counters["updates"] += 1
        self.counters["skills_executed"] += executed
        self.counters["primitive_steps"] += executed * self.env.n_steps
        metrics["skill_side"] = float(np.exp(self.state["log_side"]))
        metrics["updates_per_second"] = 1.0 / max(time.perf_counter() - started, 1e-9)
        return metrics

    def arrays(self) -> dict[str, np.ndarray]:
        """The full state in the checkpoint layout, random key included."""
        return {**state_io.state_to_arrays(self.state), RNG_KEY: np.asarray(self.key)}


def run(
    config: Config, algorithm: Algorithm, hooks: TrainingHooks, resume: ResumeState | None
) -> dict[str, Any]:
    """Train until the update budget is spent or the hooks ask to stop; from ``resume`` if given."""
    learner = BaselineLearner(config, algorithm)
    if resume is not None:
        learner.restore(resume.arrays, resume.counters)
    return run_loop(learner, config, hooks, resumed=resume is not None)
