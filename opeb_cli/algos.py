"""The learning algorithms ``opeb train --algo`` offers, and which backend runs each.

``opeb`` (the default) runs on every backend; the paper's baselines (``eb``, ``vic``, ``gcrl``)
are implemented in the JAX backend only (``backends/jax/baselines``), and asking another
backend for them is refused with one line before anything is written. OPEB's three estimators
(``pathwise``, ``per-parameter``, ``paper``) run on both backends.
"""

from __future__ import annotations

from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError

ALGOS = ("opeb", "eb", "vic", "gcrl")
BASELINE_BACKEND = "jax"


def check_backend(config: Config) -> Config:
    """Return ``config``; raise :class:`ConfigError` when its backend cannot run its algo."""
    if config.algo != "opeb" and config.backend != BASELINE_BACKEND:
        raise ConfigError(
            f"--algo {config.algo} runs on the JAX backend only (the baselines are in "
            f"backends/jax/baselines); use --backend jax, not {config.backend}"
        )
    return config
