"""The ``run.ckpt`` file: one self-describing NumPy ``.npz`` archive, read without unpickling.

Layout: every array under a flat dotted name (``policy.theta``, ``reward.posterior.0.weight``,
``replay.a`` ...) plus one entry ``__meta__``, a uint8 array holding UTF-8 JSON with the format
tag and version, the resolved config, the environment, the backend and the counters. Writing is
atomic: a temporary file in the same folder, flushed and fsynced, then renamed over the target.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "opeb-checkpoint"
VERSION = 1
META_KEY = "__meta__"


class CheckpointError(ValueError):
    """A file that is missing, unreadable, or not an opeb checkpoint of a known version."""


@dataclass
class Checkpoint:
    """The contents of a checkpoint: ``meta`` (JSON) and named arrays."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    @property
    def counters(self) -> dict[str, Any]:
        return self.meta.get("counters", {})


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``path`` atomically; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": VERSION, **checkpoint.meta}
    payload = {name: np.asarray(value, order="C") for name, value in checkpoint.arrays.items()}
    payload[META_KEY] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    handle, tmp_name = tempfile.mkstemp(prefix=".tmp-", suffix=".ckpt", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, **payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint; raise :class:`CheckpointError` with one clear line on any problem."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    if path.is_dir():
        candidate = path / "run.ckpt"
        if not candidate.exists():
            raise CheckpointError(f"{str(path)!r} is a folder without a run.ckpt")
        path = candidate
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{str(path)!r} is not an opeb checkpoint (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            if META_KEY not in archive.files:
                raise CheckpointError(f"{str(path)!r} is not an opeb checkpoint (no {META_KEY})")
            meta = json.loads(archive[META_KEY].tobytes().decode("utf-8"))
            arrays = {name: archive[name] for name in archive.files if name != META_KEY}
    except CheckpointError:
        raise
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as error:
        raise CheckpointError(f"{str(path)!r} could not be read as a checkpoint: {error}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not an opeb checkpoint (wrong format tag)")
    if meta.get("version") != VERSION:
        raise CheckpointError(
            f"{str(path)!r} has checkpoint format version {meta.get('version')!r}; "
            f"this opeb reads version {VERSION}"
        )
    return Checkpoint(meta=meta, arrays=arrays)
