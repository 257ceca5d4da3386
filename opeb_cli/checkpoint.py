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
  on image tasks ``abstraction``'s input is ``reward.abstraction_encoder.<i>.*`` (the pointwise
  encoder, ``[in, out]`` per layer, ``O`` replaced by twice its last width) and, with
  ``reward.abstraction_keypoints`` set, ``reward.abstraction_keypoints.<i>.*`` beside it (a
  ``[3, 3, in, out]`` convolution then ``[in, out]`` ones, three inputs per last-layer map);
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
- the paper estimator's own (:mod:`backends.jax.paper`, :mod:`backends.torch.paper`):
  ``state.lambda.base`` and ``state.lambda.slope`` ``[n_theta]`` (the inner actor;
  ``policy_opt``'s moments are ``mu.base`` ... for it), ``state.copies.<net>.<i>.weight`` ...
  (the persistent copies, ``[n_theta, ...]``), ``state.copies_opt.networks...`` and
  ``state.copies_opt.kl_critic...`` (their Adam states; each ``adam.count`` is ``[n_theta]``),
  ``state.kappa`` ``[n_theta, 4]`` (the inner critics) and ``state.nu`` ``[3]`` (the outer
  critic).

The JAX backend derives these names from the key paths of its state pytree
(:mod:`backends.jax.state`); another backend that writes and reads the same names and shapes can
resume a run. Writing is atomic: a temporary file in the same folder, flushed and fsynced,
renamed over the target, then the folder fsynced; the file's mode is ``0666`` less the umask, as
for any file the user writes (0644 under umask 022). Reading never unpickles
(``allow_pickle=False``) and turns every problem into one :class:`CheckpointError` line.
"""

from __future__ import annotations

import json
import math
import os
import reprlib
import stat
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
    """Read a checkpoint; raise :class:`CheckpointError` with one clear line on any problem.

    Reading is bounded before anything large is read: only a regular file is opened (a device
    such as ``/dev/zero`` never ends); its members may not claim more bytes than the file holds
    (opeb writes them uncompressed, so a member that inflates is a zip bomb); the meta is read
    first, and the file may be no larger than :func:`size_bound` of the config it holds.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    if path.is_dir():
        candidate = path / "run.ckpt"
        if not candidate.exists():
            raise CheckpointError(f"{str(path)!r} is a folder without a run.ckpt")
        path = candidate
    where = repr(str(path))
    try:
        info = path.stat()
    except OSError as error:
        raise CheckpointError(f"{where} cannot be read: {error.strerror or error}") from None
    if not stat.S_ISREG(info.st_mode):
        raise CheckpointError(f"{where} is not an opeb checkpoint (not a regular file)")
    if info.st_size > MAX_FILE:
        raise CheckpointError(f"{where} is {info.st_size:,} bytes, more than any checkpoint")
    try:
        with path.open("rb") as stream:
            if not zipfile.is_zipfile(stream):
                raise CheckpointError(
                    f"{where} is not an opeb checkpoint (not a complete .npz archive)"
                )
            with zipfile.ZipFile(stream) as archive:
                _check_member_sizes(archive, info.st_size, where)
            stream.seek(0)
            with np.load(stream, allow_pickle=False) as archive:
                if META_KEY not in archive.files:
                    raise CheckpointError(f"{where} is not an opeb checkpoint (no {META_KEY})")
                meta = _read_meta(archive[META_KEY], where)
                bound = size_bound(meta)
                if bound is not None and info.st_size > bound:
                    raise CheckpointError(
                        f"{where} is {info.st_size:,} bytes, more than the {bound:,} that a "
                        "checkpoint of its config can hold"
                    )
                arrays = {name: archive[name] for name in archive.files if name != META_KEY}
    except CheckpointError:
        raise
    except UNREADABLE as error:
        raise CheckpointError(f"{where} could not be read as a checkpoint: {error}") from None
    for name, value in arrays.items():
        # np.load hands back the raw bytes of a member that is not a .npy array.
        if not isinstance(value, np.ndarray):
            raise CheckpointError(f"{where}: its member {name!r} is not a NumPy array")
        if value.dtype.kind in "fc" and not np.all(np.isfinite(value)):
            raise CheckpointError(f"{where}: its array {name!r} holds NaN or infinite values")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not an opeb checkpoint (wrong format tag)")
    version = meta.get("version")
    if version != VERSION:
        newer = isinstance(version, int) and version > VERSION
        hint = " (written by a newer opeb; upgrade to read it)" if newer else ""
        raise CheckpointError(
            f"{where} has checkpoint format version {reprlib.repr(version)}; "
            f"this opeb reads version {VERSION}{hint}"
        )
    for key, kind in (("config", dict), ("counters", dict), ("env", str)):
        if key in meta and not isinstance(meta[key], kind):
            raise CheckpointError(f"{where}: its {key!r} is not a {kind.__name__}")
    _check_counters(meta.get("counters", {}), where)
    return Checkpoint(meta=meta, arrays=arrays)


MAX_FILE = 64 << 30  # bytes: above every size_bound of a config that fits in memory (preflight)
MAX_META = 16 << 20  # bytes of the JSON meta: a config and counters are a few kilobytes
COUNTS = ("updates", "skills_executed", "primitive_steps")


def _check_member_sizes(archive: zipfile.ZipFile, file_size: int, where: str) -> None:
    claimed = sum(member.file_size for member in archive.infolist())
    if claimed > file_size + (1 << 20):
        raise CheckpointError(
            f"{where} is not an opeb checkpoint: its members claim {claimed:,} bytes, more than "
            f"the file's {file_size:,} (opeb writes them uncompressed)"
        )
    meta = next((m for m in archive.infolist() if m.filename == f"{META_KEY}.npy"), None)
    if meta is not None and meta.file_size > MAX_META:
        raise CheckpointError(f"{where}: its {META_KEY} is {meta.file_size:,} bytes, too large")


def _read_meta(raw: Any, where: str) -> Any:
    if not isinstance(raw, np.ndarray):
        raise CheckpointError(f"{where}: its member {META_KEY!r} is not a NumPy array")
    try:
        return json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, RecursionError) as error:
        raise CheckpointError(f"{where} could not be read as a checkpoint: {error}") from None


def _check_counters(counters: dict[str, Any], where: str) -> None:
    """The counters a resume and ``opeb eval`` read: whole numbers >= 0, finite seconds."""
    for key in COUNTS:
        value = counters.get(key, 0)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise CheckpointError(
                f"{where}: its counter {key!r} is {reprlib.repr(value)}, not a whole number >= 0"
            )
    seconds = counters.get("train_seconds", 0.0)
    if (
        not isinstance(seconds, int | float)
        or isinstance(seconds, bool)
        or not 0 <= seconds < math.inf
    ):
        raise CheckpointError(
            f"{where}: its counter 'train_seconds' is {reprlib.repr(seconds)}, "
            "not a number of seconds >= 0"
        )


def size_bound(meta: Any) -> int | None:
    """The most bytes a checkpoint of the config in ``meta`` can take, or ``None`` if the meta
    holds no config this opeb can size (its reader then refuses it with its own message).

    Generous by design: four times the replay buffer, plus 16 bytes (a value, two optimiser
    moments and room to spare) per scalar of every network, once per policy parameter for the
    per-parameter and paper estimators (their parameter-specific copies), plus 64 MiB.
    """
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        return None
    import environments
    from backends.core import count_parameters
    from opeb_cli.config import Config, policy_sizes_of
    from opeb_cli.preflight import network_scalars

    try:
        config = Config.model_validate(meta["config"])
        env = environments.get_environment(config.env)
    except (ValueError, environments.UnknownEnvironmentError):
        return None
    replay = config.interaction.replay_capacity * (2 * env.obs_dim + env.action_dim) * 4
    copies = 1
    if config.estimator in ("per-parameter", "paper"):
        copies += count_parameters(policy_sizes_of(config, env))
    return (64 << 20) + 4 * replay + 16 * copies * network_scalars(config, env)
