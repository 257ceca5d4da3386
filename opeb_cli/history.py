"""A run folder's older checkpoints: ``checkpoints/update-NNNNNN.ckpt``, only the last few kept.

``run.ckpt`` is always the newest checkpoint. Before a newer one replaces it, the current file is
hard-linked (copied where the file system has no hard links) into ``checkpoints/`` under its
update count, atomically; then only the newest ``keep - 1`` of those stay, so a run folder holds
``logging.keep_checkpoints`` checkpoints in all.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

from opeb_cli.checkpoint import fsync_folder

FOLDER = "checkpoints"
PATTERN = re.compile(r"update-(\d+)\.ckpt")


def history_path(run_dir: Path, updates: int) -> Path:
    """Where the checkpoint of update ``updates`` is kept: ``checkpoints/update-000050.ckpt``."""
    return run_dir / FOLDER / f"update-{updates:06d}.ckpt"


def kept(run_dir: Path) -> list[tuple[int, Path]]:
    """The older checkpoints of ``run_dir`` as ``(updates, path)``, oldest first."""
    folder = run_dir / FOLDER
    if not folder.is_dir():
        return []
    found = []
    for path in folder.iterdir():
        match = PATTERN.fullmatch(path.name)
        if match is not None:
            found.append((int(match.group(1)), path))
    return sorted(found)


def archive(current: Path, updates: int, run_dir: Path) -> Path:
    """Keep the file ``current`` (the checkpoint of update ``updates``) in ``checkpoints/``."""
    target = history_path(run_dir, updates)
    if target.exists() and os.path.samefile(current, target):
        return target  # kept already (a run killed between keeping it and replacing run.ckpt)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp_name = tempfile.mkstemp(prefix=".tmp-", suffix=".ckpt", dir=target.parent)
    os.close(handle)
    try:
        os.unlink(tmp_name)
        try:
            os.link(current, tmp_name)
        except OSError:
            shutil.copyfile(current, tmp_name)
        os.replace(tmp_name, target)
    finally:
        # rename() of two links to one file does nothing, leaving the temporary name behind.
        Path(tmp_name).unlink(missing_ok=True)
    fsync_folder(target.parent)
    return target


def prune(run_dir: Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` older checkpoints; return the deleted paths."""
    found = kept(run_dir)
    doomed = [path for _, path in found[: max(len(found) - keep, 0)]]
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed


def discard_after(run_dir: Path, updates: int) -> list[Path]:
    """Delete the kept checkpoints of updates after ``updates`` (a run resumed before them)."""
    doomed = [path for count, path in kept(run_dir) if count > updates]
    for path in doomed:
        path.unlink()
    return doomed


def remove_partial_writes(run_dir: Path) -> list[Path]:
    """Delete the temporary files that a process killed while writing a checkpoint leaves."""
    doomed = [*run_dir.glob(".tmp-*.ckpt"), *(run_dir / FOLDER).glob(".tmp-*.ckpt")]
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed
