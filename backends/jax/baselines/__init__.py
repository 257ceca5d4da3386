"""The paper's baselines on the JAX backend: Empowerment Bandits, VIC and goal-conditioned RL.

Each learns the same skillset as OPEB (a policy from the skill ``z`` to one open-loop action, and
a skill-cube side ``l``), so ``opeb eval`` and ``opeb viz entropies`` read their checkpoints
unchanged; :func:`train` picks the baseline named by ``config.algo``.
"""

from __future__ import annotations

from typing import Any

from backends.jax.baselines import runner
from backends.protocol import ResumeState, TrainingHooks
from opeb_cli.config import Config

BASELINES = ("eb", "vic", "gcrl")


def make_algorithm(config: Config) -> runner.Algorithm:
    """The baseline ``config.algo`` as pure functions (its module is imported only then)."""
    if config.algo == "vic":
        from backends.jax.baselines import vic

        return vic.make(config)
    if config.algo == "gcrl":
        from backends.jax.baselines import gcrl

        return gcrl.make(config)
    if config.algo == "eb":
        from backends.jax.baselines import eb

        return eb.make(config)
    raise ValueError(f"{config.algo!r} is not a baseline; choose one of: {', '.join(BASELINES)}")


def train(
    config: Config, hooks: TrainingHooks, resume: ResumeState | None = None
) -> dict[str, Any]:
    """Train the baseline ``config.algo``; from ``resume`` if given. Returns the counters."""
    return runner.run(config, make_algorithm(config), hooks, resume)
