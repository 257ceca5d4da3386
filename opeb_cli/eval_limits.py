"""What ``opeb eval`` refuses before it runs anything: a sample count it cannot split or hold,
and a samples file it could not write.

The memory bound follows from the environment's sizes: every sample keeps its skill, action,
terminal observation and truth (float32), the fit holds standardised copies of the training and
validation observations (and the backend its own), an image fit also holds the encoder's
activations for the validation split, and the image default a copy of the images with their
blend maps, which the copies above are then made of. Rollouts and scoring go in fixed chunks
(:mod:`opeb_cli.evaluation`), so nothing else grows with the count.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

from environments import Environment
from opeb_cli.evaluation import MIN_SAMPLES, SPLIT
from opeb_cli.posterior_fit import DEFAULT, DEFAULT_IMAGES, LEGACY

FLOAT = 4  # bytes of a float32
RESERVE = 1 << 30  # bytes left for the libraries, the network and one chunk of rollouts


class EvalInputError(ValueError):
    """An ``opeb eval`` argument refused before any rollout."""


def bytes_per_sample(env: Environment) -> int:
    """About how many bytes one evaluated sample of ``env`` takes, at the most."""
    kept = env.skill_dim + env.action_dim + env.obs_dim + env.truth_dim
    read = env.obs_dim  # what the fit reads of each observation
    if env.image_shape is not None and DEFAULT_IMAGES.blend_maps:
        # the images with every blend map at the most (:mod:`opeb_cli.blend_maps`), a copy
        channels = env.image_shape[2]
        read = env.obs_dim * (channels + 2**channels) // channels
        kept += read
        if DEFAULT_IMAGES.blend_moments:  # and a copy with each map's three moments after it
            read += 3 * 2**channels
            kept += read
    fitted = 2 * (SPLIT[0] + SPLIT[1]) * (read + env.skill_dim)
    activations = 0.0
    if env.image_shape is not None:
        pixels = env.image_shape[0] * env.image_shape[1]
        widest = max(sum(DEFAULT.encoder_channels), sum(LEGACY.encoder_channels))
        activations = SPLIT[1] * 2 * pixels * widest  # each layer's output and its ReLU's
    return int(math.ceil(FLOAT * (kept + fitted + activations)))


def available_memory() -> int:
    """Bytes of memory available to this process now (Linux's ``MemAvailable``, else all)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def max_samples(env: Environment, available: int | None = None) -> int:
    """The most samples of ``env`` that fit in ``available`` bytes (default: available now)."""
    available = available_memory() if available is None else available
    return max(0, (available - RESERVE) // bytes_per_sample(env))


def check_sample_count(env: Environment, samples: int, available: int | None = None) -> None:
    """Refuse a count below what the 70/10/20 split needs or above what fits in memory."""
    if samples < MIN_SAMPLES:
        raise EvalInputError(
            f"--samples {samples:,} is too few: the 70/10/20 split needs at least {MIN_SAMPLES}"
        )
    available = available_memory() if available is None else available
    most = max_samples(env, available)
    if samples > most:
        raise EvalInputError(
            f"--samples {samples:,} does not fit in memory: a sample of {env.name} "
            f"({env.obs_dim} observation values) takes about {bytes_per_sample(env):,} bytes, "
            f"so the {available / 2**30:.1f} GiB available hold at most {most:,}"
        )


def check_dump_path(path: Path) -> None:
    """Refuse a samples file that could not be written (a folder, or in an unwritable place)."""
    if path.is_dir():
        raise EvalInputError(f"--dump {path} is a folder; give a file name such as samples.npz")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise EvalInputError(f"--dump {path} is not writable")
        return
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise EvalInputError(f"--dump {path} cannot be created: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise EvalInputError(f"--dump {path} cannot be created: {parent} is not writable")
    _probe_write(path, parent)


def _probe_write(path: Path, parent: Path) -> None:
    """Open ``path`` for appending (it exists) or create and remove a file in ``parent`` (its
    nearest folder that exists): the permission bits do not tell, e.g. for root on a read-only
    file system or in ``/proc``, so only a write does."""
    try:
        if path.exists():
            path.open("ab").close()  # appends nothing: the file is left as it was
        else:
            with tempfile.NamedTemporaryFile(dir=parent, prefix=".opeb-dump-probe-"):
                pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise EvalInputError(f"--dump {path} cannot be written ({reason})") from None
