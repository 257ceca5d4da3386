"""The host loop of several seeds trained as one stack: :func:`backends.loop.run_loop` per seed.

Every seed has its own hooks (its own run folder) and counters; one :meth:`step` of the stack
advances all of them by one update. Each seed is then recorded, quick-evaluated and checkpointed
exactly when its single run would be (``logging.*``), and asked whether to stop. A seed that asks
(Ctrl-C, its time budget) writes its final checkpoint and leaves the stack; so does a seed that
reaches the update budget. A seed whose step failed (a non-finite value) leaves the stack without
a new checkpoint, as a single run would end, and the others go on.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from backends import restart
from backends.protocol import TrainingHooks
from opeb_cli.config import Config


class StackedSeeds(Protocol):
    """What :func:`run_seed_loop` needs of a stack of seeds (e.g. the JAX ``SeedStack``)."""

    counters: list[dict[str, Any]]
    n_theta: int

    def __len__(self) -> int: ...

    def step(self) -> list[dict[str, float] | Exception]:
        """One update of every seed: its metrics, or the error that ends it."""

    def keep(self, indices: list[int]) -> None:
        """Keep only the seeds at ``indices``."""

    def arrays(self, index: int) -> dict[str, np.ndarray]:
        """Seed ``index``'s full state in the checkpoint layout."""

    def fresh_arrays(self, index: int, seed: int) -> dict[str, np.ndarray]:
        """Seed ``index``'s config trained with ``seed``: its initial state (a restart's)."""

    def restore(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        """Replace seed ``index``'s state by ``arrays``."""


@dataclass
class SeedOutcome:
    """How one seed's training ended: its final counters, or the error that ended it."""

    counters: dict[str, Any]
    error: Exception | None = None


def _restart_member(stack: StackedSeeds, position: int, seed: int, config: Config) -> None:
    """Draw seed ``position``'s policy, skill side and reward functions afresh (``restart.*``)."""
    arrays = restart.restart_state(
        stack.arrays(position),
        stack.counters[position],
        seed,
        lambda fresh_seed: stack.fresh_arrays(position, fresh_seed),
        config.restart.keep_replay,
    )
    stack.restore(position, arrays)


def run_seed_loop(
    stack: StackedSeeds,
    config: Config,
    hooks: Sequence[TrainingHooks],
    resumed: bool,
    seeds: Sequence[int] | None = None,
    before_checks: Callable[[], None] | None = None,
) -> list[SeedOutcome]:
    """Train every seed of ``stack`` (``hooks[i]`` is seed ``i``'s) until each is done, stopped
    or failed; one outcome per seed, in ``hooks``' order.

    ``config`` is the seeds' shared config (their budget and ``logging.*``); ``resumed``: the
    seeds continue checkpoints at their current update count, all the same. ``seeds``: each
    seed's number (its restarts' seeds derive from it, :mod:`backends.restart`); ``config.seed``
    for all when not given. ``before_checks`` is called once per update, after the step and
    before any seed's hooks: the stacked trainer hands a pending Ctrl-C to every seed's hooks
    there, so that one arriving between two seeds' checks stops them all at the same update.
    """
    seeds = list(seeds) if seeds is not None else [config.seed] * len(hooks)
    log = config.logging
    started = time.perf_counter()
    members = list(range(len(stack)))  # the original index of each seed still in the stack
    before = [counters["train_seconds"] for counters in stack.counters]
    checkpointed: list[int | None] = [
        counters["updates"] if resumed else None for counters in stack.counters
    ]
    outcomes: dict[int, SeedOutcome] = {}
    while members and stack.counters[0]["updates"] < config.budget.updates:
        results = stack.step()
        if before_checks is not None:
            before_checks()
        staying: list[int] = []
        for position, (member, result) in enumerate(zip(members, results)):
            counters = stack.counters[position]
            if isinstance(result, Exception):
                outcomes[member] = SeedOutcome(dict(counters), result)
                continue
            counters["train_seconds"] = before[member] + time.perf_counter() - started
            seed_hooks, done = hooks[member], counters["updates"]
            record: dict[str, Any] = {}
            if done % log.quick_eval_every == 0:
                record.update(seed_hooks.quick_eval(stack.arrays(position)))
            record.update(restart.check_evaluation(  # calls quick_eval at once, if at all
                config,
                counters,
                lambda fit, hooks_=seed_hooks, at=position: hooks_.quick_eval(
                    stack.arrays(at), fit
                ),
            ))
            reason = restart.restart_reason(config, counters, {**result, **record})
            if reason is not None:
                _restart_member(stack, position, seeds[member], config)
                record["restart"] = reason
            if done % log.log_every == 0 or record or done == config.budget.updates:
                seed_hooks.record({**counters, "n_theta": stack.n_theta, **result, **record})
            if done % log.checkpoint_every == 0:
                seed_hooks.checkpoint(stack.arrays(position), dict(counters))
                checkpointed[member] = done
            if seed_hooks.should_stop() or done >= config.budget.updates:
                if checkpointed[member] != done:
                    seed_hooks.checkpoint(stack.arrays(position), dict(counters))
                    checkpointed[member] = done
                outcomes[member] = SeedOutcome(dict(counters))
                continue
            staying.append(position)
        stack.keep(staying)
        members = [members[position] for position in staying]
    for position, member in enumerate(members):  # only when the loop starts at its budget
        counters = stack.counters[position]
        if checkpointed[member] != counters["updates"]:
            hooks[member].checkpoint(stack.arrays(position), dict(counters))
        outcomes[member] = SeedOutcome(dict(counters))
    return [outcomes[index] for index in range(len(hooks))]
