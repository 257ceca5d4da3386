"""`opeb train --tensorboard`: the metrics as TensorBoard event files in ``RUN/tensorboard/``.

Every numeric key of every ``metrics.jsonl`` record becomes a scalar of that name at step
``updates`` (``quick_nats`` among them, when a quick check ran); the resolved config is logged
once as hyperparameters (the HParams plugin, keys flattened to ``section.key``, lists as text,
with ``quick_nats`` as its metric) and as YAML text (tag ``config/text_summary``). The writer
is tensorboardX (the ``tensorboard`` extra), which needs neither TensorFlow nor torch; without it,
:func:`check_available` raises a :class:`~opeb_cli.resolve.ConfigError` naming the install.
A resumed run adds a new event file beside the old ones.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from opeb_cli.resolve import ConfigError

FOLDER = "tensorboard"
INSTALL = "pip install -e '.[tensorboard]'"


def check_available() -> None:
    """Raise a one-line :class:`ConfigError` when tensorboardX is not installed."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        raise ConfigError(
            f"--tensorboard needs 'tensorboardX', which is not installed; install it with: "
            f"{INSTALL}"
        ) from None


def flatten(config: dict[str, Any], prefix: str = "") -> dict[str, str | float | bool]:
    """``{"policy": {"lr": 1e-3}}`` as ``{"policy.lr": 1e-3}``; lists and ``None`` as text."""
    flat: dict[str, str | float | bool] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        elif isinstance(value, bool | str):
            flat[name] = value
        elif isinstance(value, int | float):
            flat[name] = float(value)
        else:
            flat[name] = yaml.safe_dump(value, default_flow_style=True).strip()
    return flat


class TensorBoardLog:
    """A writer of one run's event files; :meth:`record` takes a ``metrics.jsonl`` row."""

    def __init__(self, run_dir: Path, config: dict[str, Any]) -> None:
        check_available()
        from tensorboardX import SummaryWriter
        from tensorboardX.summary import hparams

        self.folder = run_dir / FOLDER
        self._writer = SummaryWriter(logdir=str(self.folder), flush_secs=30)
        for summary in hparams(flatten(config), {"quick_nats": math.nan}):
            self._writer.file_writer.add_summary(summary)
        self._writer.add_text(
            "config", "```\n" + yaml.safe_dump(config, sort_keys=False) + "```", 0
        )

    def record(self, row: dict[str, Any]) -> None:
        """Log every finite numeric value of ``row`` at step ``row["updates"]``."""
        step = int(row.get("updates", 0))
        for key, value in row.items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            if math.isfinite(value):
                self._writer.add_scalar(key, value, step)

    def close(self) -> None:
        self._writer.close()
