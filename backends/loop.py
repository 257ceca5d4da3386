"""The framework-neutral host loop shared by every backend: update, record, evaluate, checkpoint.

A backend's learner does one interaction phase and one update per :meth:`LoopLearner.step` and
hands out its full state as named NumPy arrays; :func:`run_loop` does the rest the same way for
JAX and torch: the wall-clock counter, records every ``logging.log_every`` updates (and with a
quick evaluation, and at the budget), checkpoints every ``logging.checkpoint_every`` updates and
at the end, and stopping when the hooks ask. :func:`restore_counters` reads a checkpoint's
counters back, checking their types.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from backends import restart
from backends.protocol import TrainingHooks
from opeb_cli.checkpoint import CheckpointError
from opeb_cli.config import Config

RESTART_COUNTERS = ("restarts", "restarted_at")  # backends.restart: kept where a run restarted
RESUMED_COUNTERS = (
    ("updates", int),
    ("skills_executed", int),
    ("primitive_steps", int),
    ("train_seconds", float),
)


class LoopLearner(Protocol):
    """What :func:`run_loop` needs of a backend's learner."""

    counters: dict[str, Any]

    @property
    def n_theta(self) -> int:
        """The number of policy parameters (recorded with every metrics row)."""

    def step(self) -> dict[str, float]:
        """One interaction phase and one update; that update's metrics (counters advanced)."""

    def arrays(self) -> dict[str, np.ndarray]:
        """The full state in the checkpoint layout."""

    def fresh_arrays(self, seed: int) -> dict[str, np.ndarray]:
        """A new learner's initial state for ``seed``, in the checkpoint layout (a restart's)."""

    def restore(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> str | None:
        """Continue from ``arrays`` and ``counters``."""


def restore_counters(counters: dict[str, Any], saved: dict[str, Any]) -> None:
    """Copy a checkpoint's ``updates``, ``skills_executed``, ``primitive_steps`` and
    ``train_seconds`` into ``counters`` (raises ``CheckpointError`` when one is missing)."""
    for name, kind in RESUMED_COUNTERS:
        value = saved.get(name)
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise CheckpointError(f"the checkpoint's counters lack {name!r}")
        counters[name] = kind(value)
    for name in RESTART_COUNTERS:  # absent in a run that never restarted
        value = saved.get(name, counters.get(name))
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise CheckpointError(f"the checkpoint's counter {name!r} is not a whole number >= 0")
        counters[name] = value


def restart_learner(learner: LoopLearner, config: Config) -> None:
    """Draw ``learner``'s policy, skill side and reward functions afresh (``restart.*``),
    keeping its replay, observation statistics, random state and counters."""
    counters = learner.counters
    arrays = restart.restart_state(
        learner.arrays(), counters, config.seed, learner.fresh_arrays, config.restart.keep_replay
    )
    learner.restore(arrays, dict(counters))


def run_loop(
    learner: LoopLearner,
    config: Config,
    hooks: TrainingHooks,
    resumed: bool,
    agree: Callable[[bool], bool] | None = None,
) -> dict[str, Any]:
    """Train ``learner`` until the update budget is spent or the hooks ask to stop.

    ``resumed``: the learner continues a checkpoint (its update count is already written, so
    stopping at once writes nothing new). ``agree``: in a run of several processes, turns this
    process's wish to stop into the decision of process 0, so that all stop after the same
    update. Returns the final counters.
    """
    log = config.logging
    started = time.perf_counter()
    seconds_before = learner.counters["train_seconds"]
    checkpointed = learner.counters["updates"] if resumed else None
    while learner.counters["updates"] < config.budget.updates:
        metrics = learner.step()
        learner.counters["train_seconds"] = seconds_before + time.perf_counter() - started
        done = learner.counters["updates"]
        record: dict[str, Any] = {}
        if done % log.quick_eval_every == 0:
            record.update(hooks.quick_eval(learner.arrays()))
        record.update(restart.check_evaluation(
            config, learner.counters, lambda fit: hooks.quick_eval(learner.arrays(), fit)
        ))
        reason = restart.restart_reason(config, learner.counters, {**metrics, **record})
        if agree is not None and config.restart.below is not None:
            restart_now = agree(reason is not None)  # process 0's decision, for every process
        else:
            restart_now = reason is not None
        if restart_now:
            restart_learner(learner, config)
            record["restart"] = reason or "process 0 restarted the run"
        if done % log.log_every == 0 or record or done == config.budget.updates:
            hooks.record({**learner.counters, "n_theta": learner.n_theta, **metrics, **record})
        if done % log.checkpoint_every == 0:
            hooks.checkpoint(learner.arrays(), dict(learner.counters))
            checkpointed = done
        stop = hooks.should_stop()
        if agree is not None:
            stop = agree(stop)
        if stop:
            break
    if checkpointed != learner.counters["updates"]:
        hooks.checkpoint(learner.arrays(), dict(learner.counters))
    return dict(learner.counters)
