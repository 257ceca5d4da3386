"""One writer per run folder: an exclusive ``flock`` on ``RUN/.lock`` for as long as a run trains.

``opeb train`` (new or ``--resume``, and process 0 of a run of several) holds the lock from
before it writes anything in the folder until it exits. The kernel releases a ``flock`` when its
process dies, however it dies, so a SIGKILL never leaves a stale lock; the file itself stays and
means nothing on its own. The holder writes its PID into the file, so a second writer's refusal
can name it. Readers (``opeb eval``, ``opeb viz``) take no lock: they ask :func:`holder` and
write nothing into a folder that a training holds.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_NAME = ".lock"


class RunLockError(ValueError):
    """A run folder that another process is training, or where no lock file can be made."""


class RunLock:
    """A held lock; :meth:`release` (or the process's end) lets the next writer in."""

    def __init__(self, run_dir: Path, handle: int) -> None:
        self.run_dir = run_dir
        self._handle: int | None = handle

    def release(self) -> None:
        if self._handle is not None:
            os.close(self._handle)
            self._handle = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def acquire(run_dir: Path) -> RunLock:
    """Take the folder's lock without waiting; :class:`RunLockError` if another process has it."""
    path = run_dir / LOCK_NAME
    try:
        handle = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as error:
        raise RunLockError(
            f"run folder {str(run_dir)!r} cannot be written ({error.strerror or error}); "
            "a training needs to write its checkpoints there"
        ) from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _read_pid(handle)
        os.close(handle)
        raise RunLockError(_busy(run_dir, pid)) from None
    except OSError as error:
        os.close(handle)
        raise RunLockError(
            f"run folder {str(run_dir)!r} cannot be locked ({error.strerror or error})"
        ) from None
    os.ftruncate(handle, 0)
    os.write(handle, f"{os.getpid()}\n".encode())
    return RunLock(run_dir, handle)


def holder(run_dir: Path) -> int | None:
    """The PID of the process training in ``run_dir`` (``-1`` if unknown), or ``None`` if none."""
    try:
        handle = os.open(run_dir / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _read_pid(handle)
    except OSError:
        return None
    finally:
        os.close(handle)
    return None


def refuse_if_training(run_dir: Path, what: str) -> None:
    """Raise :class:`RunLockError` if a training holds ``run_dir``: ``what`` would write there."""
    pid = holder(run_dir)
    if pid is not None:
        raise RunLockError(f"{_busy(run_dir, pid)}; {what}")


def _busy(run_dir: Path, pid: int) -> str:
    who = f"process {pid}" if pid > 0 else "another process"
    return f"run folder {str(run_dir)!r} is being trained by {who} (opeb train holds its lock)"


def _read_pid(handle: int) -> int:
    try:
        text = os.pread(handle, 32, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else -1
    except (OSError, ValueError):
        return -1
