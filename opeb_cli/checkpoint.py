"""The ``run.ckpt`` file: one self-describing NumPy ``.npz`` archive, read without unpickling.

Every array is stored under a flat dotted name, plus one entry ``__meta__``: a uint8 array holding
UTF-8 JSON with ``format`` (``"opeb-checkpoint"``), ``version``, the resolved ``config``, ``env``,
``backend``, ``algo``, ``estimator`` and the ``counters`` (``updates``, ``skills_executed``,
``primitive_steps``, ``train_seconds``, ``devices``). Names, shapes for a config with
``d = skill_dim``, ``D = action_dim``, ``O = obs_dim``, ``C`` replay capacity, ``K`` KL critics:

The skillset and reward functions (read by :mod:`opeb_cli.skillset`, evaluation and figures):

- ``policy.theta`` ``[n_theta]`` float32, the policy's flat parameters (``W`` row-major, then
  ``b``, layer by layer); ``skill_side.log_side`` ``[]``, ``log l``;
- ``reward.<net>.<i>.weight`` ``[in, out]`` / ``.bias`` ``[out]`` for ``latent_model`` (input:
  ``D`` + 1 candidate feature), ``abstraction`` (``O`` + 1), ``posterior`` (latent + 1);
  ``reward.kl_critic.<i>.weight`` ``[K, in, out]`` / ``.bias`` ``[K, out]`` (the ensemble, stacked);
- ``reward.obs_mean`` / ``reward.obs_std`` ``[O]``: the standardisation of ``s_n``.

The replay buffer (a FIFO ring): ``replay.s0`` ``[C, O]``, ``replay.a`` ``[C, D]``,
``replay.s_n`` ``[C, O]`` float32; ``replay.size`` and ``replay.cursor`` (next slot) int32 ``[]``.

The rest of the learner state, which ``opeb train --resume`` needs (``state.*``):

- ``state.rng_key``: the backend's random state; for JAX the raw threefry key, uint32 ``[2]``
  (another backend may not be able to use it and would reseed);
- ``state.<opt>.adam.count`` int32 ``[]`` (Adam's step count), ``state.<opt>.adam.mu`` and
  ``.nu`` (first and second moments, float32, each shaped like its parameter) and, where the step
  size decays, ``state.<opt>.schedule.count`` int32 ``[]`` (steps taken on the schedule). The
  optimisers ``<opt>`` and the parameters their moments mirror:

  - ``policy_opt``: ``policy.theta`` (``mu`` and ``nu`` are ``[n_theta]``); with
    ``policy.optimizer: sgd`` only ``schedule.count``;
  - ``side_opt``: ``skill_side.log_side``;
  - ``reward_opt.networks``: ``mu.<net>.<i>.weight`` ... for the latent model, abstraction and
    posterior, named as ``reward.<net>.<i>.weight`` ...;
  - ``reward_opt.kl_critic``: ``mu.<i>.weight`` ... for ``reward.kl_critic.<i>.weight`` ...;

- ``state.kappa`` ``[n_theta + 1, 3]`` (per-parameter estimator only): each copy's inner critic
  ``(k0, k1, k2)``, the skill side's last.

The JAX backend derives these names from the key paths of its state pytree
(:mod:`backends.jax.state`); another backend that writes and reads the same names and shapes can
resume a run. Writing is atomic: a temporary file in the same folder, flushed and fsynced,
renamed over the target, then the folder fsynced; the file's mode is ``0666`` less the umask, as
for any file the user writes (0644 under umask 022). Reading never unpickles
(``allow_pickle=False``) and turns every problem into one :class:`CheckpointError` line.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "opeb-checkpoint"
VERSION = 1
META_KEY = "__meta__"
RNG_KEY = "state.rng_key"
# What reading a damaged or hostile archive can raise: truncated or corrupt members, object
# arrays refused by allow_pickle=False, encrypted members (RuntimeError), unknown compression.
UNREADABLE = (
    OSError,
    ValueError,
    KeyError,
    EOFError,
    RuntimeError,
    NotImplementedError,
    struct.error,
    zipfile.BadZipFile,
    zlib.error,
)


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
        # mkstemp makes the file 0600; give it the mode open() would have: 0666 less the umask.
        if hasattr(os, "fchmod"):
            os.fchmod(handle, 0o666 & ~current_umask())
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, **payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)
    return path


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (a no-op where a folder cannot be opened: Windows)."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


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
        raise CheckpointError(
            f"{str(path)!r} is not an opeb checkpoint (not a complete .npz archive)"
        )
    try:
        with np.load(path, allow_pickle=False) as archive:
            if META_KEY not in archive.files:
                raise CheckpointError(f"{str(path)!r} is not an opeb checkpoint (no {META_KEY})")
            members = {name: archive[name] for name in archive.files}
    except CheckpointError:
        raise
    except UNREADABLE as error:
        raise CheckpointError(f"{str(path)!r} could not be read as a checkpoint: {error}") from None
    for name, value in members.items():
        # np.load hands back the raw bytes of a member that is not a .npy array.
        if not isinstance(value, np.ndarray):
            raise CheckpointError(f"{str(path)!r}: its member {name!r} is not a NumPy array")
    try:
        meta = json.loads(members.pop(META_KEY).tobytes().decode("utf-8"))
    except ValueError as error:
        raise CheckpointError(f"{str(path)!r} could not be read as a checkpoint: {error}") from None
    arrays = members
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not an opeb checkpoint (wrong format tag)")
    version = meta.get("version")
    if version != VERSION:
        newer = isinstance(version, int) and version > VERSION
        hint = " (written by a newer opeb; upgrade to read it)" if newer else ""
        raise CheckpointError(
            f"{str(path)!r} has checkpoint format version {version!r}; "
            f"this opeb reads version {VERSION}{hint}"
        )
    for key, kind in (("config", dict), ("counters", dict), ("env", str)):
        if key in meta and not isinstance(meta[key], kind):
            raise CheckpointError(f"{str(path)!r}: its {key!r} is not a {kind.__name__}")
    return Checkpoint(meta=meta, arrays=arrays)
