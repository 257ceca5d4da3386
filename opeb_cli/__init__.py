"""opeb's command-line side: configs, presets, run directories, checkpoints, evaluation, plots."""

__version__ = "0.1.0"
