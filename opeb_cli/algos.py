"""The learning algorithms ``opeb train --algo`` offers, and which backend runs each.

``opeb`` (the default) runs on every backend; the paper's baselines (``eb``, ``vic``, ``gcrl``)
are implemented in the JAX backend only (``backends/jax/baselines``), and asking another
backend for them is refused with one line before anything is written. So is OPEB's ``paper``
estimator on any backend but JAX.
"""

from __future__ import annotations

from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError

ALGOS = ("opeb", "eb", "vic", "gcrl")
BASELINE_BACKEND = "jax"
PAPER_BACKEND = "jax"  # estimator paper: backends/jax/paper.py has no torch twin yet


def check_backend(config: Config) -> Config:
    """Return ``config``; raise :class:`ConfigError` when its backend cannot run its algo (or
    its estimator)."""
    if config.algo != "opeb" and config.backend != BASELINE_BACKEND:
        raise ConfigError(
            f"--algo {config.algo} runs on the JAX backend only (the baselines are in "
            f"backends/jax/baselines); use --backend jax, not {config.backend}"
        )
    if config.estimator == "paper" and config.backend != PAPER_BACKEND:
        raise ConfigError(
            f"estimator paper runs on the JAX backend only so far (backends/jax/paper.py); use "
            f"--backend jax, not {config.backend}"
        )
    return config
