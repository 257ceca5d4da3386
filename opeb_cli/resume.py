"""``opeb train --resume``: which run and checkpoint, which config, and the run folder made ready.

A resumed run takes its config from the checkpoint. Only ``budget.*`` (to extend a run, e.g.
``--set budget.updates=4000``; a longer budget also stretches a decaying step size from there on),
``logging.*`` (how often to log, evaluate and checkpoint) and ``backend`` (``--backend torch``
continues a JAX run under torch from the same arrays, ``--backend jax`` a torch run under JAX;
the random stream then restarts from the run's random state) may change. ``--env``, ``--seed``
and ``--set`` values equal to the run's are accepted; any other change is refused with one line
naming the key, as are ``--preset``, ``--config`` and ``--out``, which would rebuild the
config or move the run. Everything is checked before a file is touched.

Preparing the folder: ``metrics.jsonl`` loses every record newer than the checkpoint (and a line
cut short by a killed process), so no update is recorded twice; partial checkpoint writes are
deleted; resuming from an older checkpoint of the run makes it ``run.ckpt`` again and deletes the
kept checkpoints after it.
"""

from __future__ import annotations

import json
import os
import reprlib
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

import environments
from backends.protocol import ResumeState
from opeb_cli import history
from opeb_cli.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError, deep_merge, describe_validation_error, parse_sets
from opeb_cli.skillset import checked_side

RESUMABLE = ("budget", "logging", "backend")
CHECKPOINT_NAME = "run.ckpt"


@dataclass
class ResumePlan:
    """A checked resume: the run folder, the checkpoint it continues and the config to use."""

    run_dir: Path
    checkpoint_path: Path
    checkpoint: Checkpoint
    config: Config
    fingerprint: tuple[int, int, int] | None = None  # the checkpoint file as it was read

    @property
    def updates(self) -> int:
        return int(self.checkpoint.counters.get("updates", 0))

    @property
    def counters(self) -> dict[str, Any]:
        return dict(self.checkpoint.counters)

    @property
    def state(self) -> ResumeState:
        return ResumeState(arrays=self.checkpoint.arrays, counters=self.counters)


def locate(path: Path) -> tuple[Path, Path]:
    """``(run folder, checkpoint file)`` for a run folder, its ``run.ckpt`` or a kept checkpoint."""
    if path.is_dir():
        return path, path / CHECKPOINT_NAME
    if path.parent.name == history.FOLDER and history.PATTERN.fullmatch(path.name):
        return path.parent.parent, path
    return path.parent, path


def plan_resume(
    path: Path,
    sets: list[str],
    *,
    env: str | None = None,
    seed: int | None = None,
    backend: str | None = None,
    preset: str | None = None,
    config_file: Path | None = None,
    out: Path | None = None,
) -> ResumePlan:
    """Check everything about resuming ``path`` with these options; change nothing on disk."""
    for option, value in (("--preset", preset), ("--config", config_file), ("--out", out)):
        if value is not None:
            raise ConfigError(
                f"--resume continues the run with its own config in its own folder; drop {option}"
                " (change budget.* or logging.* with --set)"
            )
    run_dir, file = locate(path)
    fingerprint = file_fingerprint(file)
    checkpoint = load_checkpoint(file)
    where = repr(str(file))
    try:
        stored = checkpoint.config
        old = Config.model_validate(stored)
    except KeyError:
        raise CheckpointError(f"{where} holds no config") from None
    except ValidationError as error:
        problem = describe_validation_error(error)
        raise CheckpointError(f"{where}: its config does not fit this opeb: {problem}") from None
    try:
        environments.get_environment(old.env)
    except environments.UnknownEnvironmentError as error:
        raise CheckpointError(
            f"{where} is a checkpoint of environment {reprlib.repr(old.env)}, which cannot be "
            f"built here: {error}"
        ) from None
    if "skill_side.log_side" in checkpoint.arrays:
        try:
            log_side = float(np.asarray(checkpoint.arrays["skill_side.log_side"]).item())
        except (TypeError, ValueError):
            raise CheckpointError(f"{where}: its skill_side.log_side is not a number") from None
        checked_side(old, log_side)
    if checkpoint.meta.get("env", old.env) != old.env:
        raise CheckpointError(
            f"{where} is inconsistent: its env is {checkpoint.meta.get('env')!r}, "
            f"its config's {old.env!r}"
        )
    if env is not None and env != old.env:
        raise CheckpointError(f"{where} is a checkpoint of environment {old.env!r}, not {env!r}")
    flags = {
        key: value
        for key, value in (("env", env), ("seed", seed), ("backend", backend))
        if value is not None
    }
    config = resumed_config(old, sets, flags)
    counters = checkpoint.counters
    done = int(counters.get("updates", 0))
    if config.budget.updates <= done:
        raise ConfigError(
            f"the run already has {done} updates of budget.updates={config.budget.updates}; "
            f"extend it with --set budget.updates=N (N > {done})"
        )
    spent = float(counters.get("train_seconds", 0.0))
    if config.budget.seconds is not None and spent >= config.budget.seconds:
        raise ConfigError(
            f"the run's time budget of {config.budget.seconds:g} s is spent ({spent:.0f} s "
            "trained); extend it with --set budget.seconds=S, or budget.seconds=null"
        )
    return ResumePlan(
        run_dir=run_dir,
        checkpoint_path=file,
        checkpoint=checkpoint,
        config=config,
        fingerprint=fingerprint,
    )


def file_fingerprint(path: Path) -> tuple[int, int, int] | None:
    """``(inode, size, mtime_ns)`` of ``path``: it changes whenever a checkpoint is rewritten."""
    try:
        info = path.stat()
    except OSError:
        return None
    return info.st_ino, info.st_size, info.st_mtime_ns


def resumed_config(old: Config, sets: list[str], flags: dict[str, Any]) -> Config:
    """``old`` with the ``--set`` values and flags of a resume; :class:`ConfigError` if they
    change anything but ``budget.*``, ``logging.*`` and the backend."""
    merged = deep_merge(deep_merge(old.model_dump(mode="json"), parse_sets(sets)), flags)
    try:
        config = Config.model_validate(merged)
    except ValidationError as error:
        raise ConfigError(describe_validation_error(error)) from None
    for key, before, after in changed_keys(
        old.model_dump(mode="json"), config.model_dump(mode="json")
    ):
        if key.split(".")[0] not in RESUMABLE:
            raise ConfigError(
                f"--resume cannot change {key!r} ({before!r} -> {after!r}): it would no longer "
                "be the same run; only budget.*, logging.* and the backend may change"
            )
    return config


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """The dotted key paths where two config dumps differ, with the old and the new value."""
    if isinstance(old, dict) and isinstance(new, dict):
        changes = []
        for key in [*old, *(key for key in new if key not in old)]:
            path = f"{prefix}.{key}" if prefix else str(key)
            changes.extend(changed_keys(old.get(key), new.get(key), path))
        return changes
    return [] if old == new else [(prefix, old, new)]


def prepare_run_dir(plan: ResumePlan) -> list[str]:
    """Make the run folder continue from the plan's checkpoint; return notes on what changed."""
    run_dir, updates, notes = plan.run_dir, plan.updates, []
    history.remove_partial_writes(run_dir)
    target = run_dir / CHECKPOINT_NAME
    if plan.checkpoint_path.resolve() != target.resolve():
        save_checkpoint(target, plan.checkpoint)
        notes.append(f"{plan.checkpoint_path} is run.ckpt again")
    later = history.discard_after(run_dir, updates)
    if later:
        notes.append(f"deleted {len(later)} kept checkpoint(s) after update {updates}")
    dropped = truncate_metrics(run_dir / "metrics.jsonl", updates)
    if dropped:
        notes.append(f"dropped {dropped} metrics record(s) after update {updates}")
    write_atomically(
        run_dir / "config.yaml",
        yaml.safe_dump(plan.config.model_dump(mode="json"), sort_keys=False),
    )
    return notes


def truncate_metrics(path: Path, updates: int) -> int:
    """Keep the records of ``path`` up to update ``updates``; return how many lines were dropped.

    A line that is not a complete JSON record (the end of a file whose writer was killed) is
    dropped too. A missing file stays missing.
    """
    if not path.exists():
        return 0
    kept, dropped = [], 0
    for line in path.read_text("utf-8").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if isinstance(record, dict) and isinstance(record.get("updates"), int):
            if record["updates"] <= updates:
                kept.append(line)
                continue
        dropped += 1
    if dropped:
        write_atomically(path, "".join(f"{line}\n" for line in kept))
    return dropped


def write_atomically(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` through a temporary file in the same folder (mode kept)."""
    handle, tmp_name = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    try:
        if path.exists():
            os.chmod(tmp_name, path.stat().st_mode & 0o777)
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
