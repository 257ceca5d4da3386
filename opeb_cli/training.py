"""The host side of a training run: its folder, the hooks a backend reports through, progress.

A run folder holds ``config.yaml`` (the resolved config), ``metrics.jsonl`` (one JSON object per
record, non-finite numbers as ``null``), ``run.ckpt`` (the latest checkpoint) and the ones before
it in ``checkpoints/`` (:mod:`opeb_cli.history`). On a terminal a progress bar shows the updates
done and a few key metrics; otherwise each record prints one plain line. The first Ctrl-C or
SIGTERM asks the backend to stop after the current update and write its checkpoint, then exits
with code 130 or 143 (:mod:`opeb_cli.signals`); a second one aborts at once, keeping the last
checkpoint. A run resumed from a checkpoint
(:mod:`opeb_cli.resume`) continues in its own folder and appends to its ``metrics.jsonl``. In a
run of several processes (:mod:`opeb_cli.distributed`) process 0 alone writes; the others train
with :class:`FollowerHooks`, which write nothing.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
import threading
import time
from contextlib import nullcontext
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from rich.console import Console
from rich.progress import Progress

from backends.protocol import Backend
from opeb_cli import history, provenance, run_lock, signals
from opeb_cli.checkpoint import Checkpoint, save_checkpoint
from opeb_cli.config import Config
from opeb_cli.progress import COMPILING, TRAINING, TrainingProgress, compact_metrics
from opeb_cli.resolve import ConfigError
from opeb_cli.resume import ResumePlan, file_fingerprint, prepare_run_dir

CHECKPOINT_NAME = "run.ckpt"
KEY_METRICS = (
    "reward",
    "log_q",
    "kl_replay",
    "kl_onpolicy_measured",
    "kl_onpolicy_predicted",
    "skill_side",
    "quick_nats",
    "updates_per_second",
)


class RunDirError(ValueError):
    """A run folder that cannot be used (it already holds a run, or it is not a folder)."""


class TrainingInterrupted(Exception):
    """Ctrl-C (exit code 130) or SIGTERM (143) ended training; what was saved has been printed."""

    def __init__(self, exit_code: int = 130) -> None:
        super().__init__(exit_code)
        self.exit_code = exit_code


class TrainingFailed(RuntimeError):
    """Training cannot go on (a checkpoint could not be written); the message says what is kept."""


def runs_root() -> Path:
    """The folder that holds runs by default: ``$OPEB_RUNS_DIR``, else ``runs`` in the cwd."""
    return Path(os.environ.get("OPEB_RUNS_DIR", "runs"))


def default_run_dir(config: Config) -> Path:
    """``<runs root>/<env>-<estimator>-<YYYYmmdd-HHMMSS>``, suffixed if that name is taken.

    A baseline's run is named after its algorithm instead: ``<env>-<algo>-<time>``.
    """
    method = config.estimator if config.algo == "opeb" else config.algo
    # An outside environment's spec (gym:ID?key=value) becomes a plain folder name.
    env = re.sub(r"[^A-Za-z0-9._-]+", "-", config.env).strip("-")
    stem = f"{env}-{method}-{datetime.now():%Y%m%d-%H%M%S}"
    path, index = runs_root() / stem, 2
    while path.exists():
        path, index = runs_root() / f"{stem}-{index}", index + 1
    return path


def latest_checkpoint(root: Path) -> Path:
    """The ``run.ckpt`` of the latest finished run in ``root``: its run folders (``root/RUN``)
    and their seeds (``root/RUN/seed-N``), not deeper; a run still training is passed over."""
    found = [
        path
        for pattern in (f"*/{CHECKPOINT_NAME}", f"*/seed-*/{CHECKPOINT_NAME}")
        for path in root.glob(pattern)
        if path.is_file() and run_lock.holder(path.parent) is None
    ]
    if not found:
        raise RunDirError(
            f"no finished run (a folder with a {CHECKPOINT_NAME} that is not training) in "
            f"{str(root)!r}; pass a checkpoint path"
        )
    return max(found, key=lambda path: path.stat().st_mtime)


def check_run_dir(path: Path) -> None:
    """Refuse a path that is a file, a folder that already holds something, or one that cannot
    be made (under a file, or in a folder without write permission)."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise RunDirError(
            f"run folder {str(path)!r} already exists and is not empty; choose another --out"
        )
    parent = path
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise RunDirError(f"run folder {str(path)!r} cannot be made: {str(parent)!r} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(
            f"run folder {str(path)!r} cannot be made: {str(parent)!r} is not writable"
        )


def make_run_dir(path: Path, config: Config) -> run_lock.RunLock:
    """Create the run folder, take its lock and write ``config.yaml``; leave nothing behind if
    any of it fails."""
    check_run_dir(path)
    made = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise RunDirError(
            f"run folder {str(path)!r} cannot be made ({error.strerror or error})"
        ) from None
    try:
        lock = run_lock.acquire(path)
    except run_lock.RunLockError:
        if made:
            _remove_run_dir(path)
        raise
    try:
        others = [item.name for item in path.iterdir() if item.name != run_lock.LOCK_NAME]
        if others:  # another process made it between the check and the lock
            raise RunDirError(
                f"run folder {str(path)!r} already exists and is not empty; choose another --out"
            )
        (path / "config.yaml").write_text(
            yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), "utf-8"
        )
    except OSError as error:
        lock.release()
        _remove_run_dir(path)
        raise RunDirError(
            f"run folder {str(path)!r} cannot be written ({error.strerror or error})"
        ) from None
    except RunDirError:
        lock.release()
        raise
    return lock


def _remove_run_dir(path: Path) -> None:
    """Delete a run folder this process made before it held a checkpoint (what it wrote)."""
    for name in ("config.yaml", "metrics.jsonl", run_lock.LOCK_NAME):
        (path / name).unlink(missing_ok=True)
    for folder in (path / history.FOLDER, path):
        try:
            folder.rmdir()
        except OSError:
            pass


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: arrays become lists, NaN and infinities become ``None``."""
    if isinstance(value, dict):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    return jsonable(np.asarray(value).tolist())


class RunHooks:
    """The :class:`~backends.protocol.TrainingHooks` of one run folder."""

    def __init__(
        self,
        config: Config,
        out_dir: Path,
        metrics: IO[str],
        console: Console,
        progress: Progress | None,
        resumed: dict[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.run_dir = out_dir
        self.checkpoint_path = out_dir / CHECKPOINT_NAME
        self.console = console
        self.stop_reason: str | None = None
        self.written_updates: int | None = None if resumed is None else int(resumed["updates"])
        self._metrics = metrics
        self._progress = progress
        self._task = (
            progress.add_task(
                COMPILING,
                total=config.budget.updates,
                completed=self.written_updates or 0,
                metrics="",
            )
            if progress is not None
            else None
        )
        self._latest: dict[str, float] = {}
        self._updates_done = self.written_updates or 0
        self._started = time.monotonic()
        self._seconds_before = 0.0 if resumed is None else float(resumed.get("train_seconds", 0))
        self.provenance = provenance.provenance()
        self.tensorboard: Any = None  # a tb_log.TensorBoardLog with --tensorboard

    def record(self, metrics: dict[str, Any]) -> None:
        row = jsonable(metrics)
        self._metrics.write(json.dumps(row, allow_nan=False) + "\n")
        self._metrics.flush()
        if isinstance(row.get("restart"), str):
            self.console.print(f"restart: {row['restart']}", markup=False, highlight=False)
        if self.tensorboard is not None:
            self.tensorboard.record(row)
        self._latest.update(
            {key: row[key] for key in KEY_METRICS if isinstance(row.get(key), int | float)}
        )
        shown = "  ".join(f"{key} {value:.4g}" for key, value in self._latest.items())
        done = row.get("updates", 0)
        if self._progress is not None and self._task is not None:
            # should_stop, called after this record, counts update `done` itself.
            self._updates_done = max(self._updates_done, int(done) - 1)
            self._progress.update(self._task, completed=done, description=TRAINING, metrics=shown)
            if isinstance(self._progress, TrainingProgress):
                self._progress.show_metrics(compact_metrics(self._latest))
        else:
            elapsed = time.monotonic() - self._started
            self.console.print(
                f"update {done}/{self.config.budget.updates}  {shown}  {elapsed:.0f} s",
                markup=False,
                highlight=False,
                soft_wrap=True,
            )

    def checkpoint(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        """Write ``run.ckpt``; keep the one it replaces in ``checkpoints/``, pruned to the limit."""
        updates = int(counters.get("updates", 0))
        keep = self.config.logging.keep_checkpoints
        previous = self.written_updates
        try:
            if keep > 1 and previous not in (None, updates) and self.checkpoint_path.exists():
                history.archive(self.checkpoint_path, previous, self.run_dir)
            save_checkpoint(self.checkpoint_path, Checkpoint(self._meta(counters), arrays))
            history.prune(self.run_dir, keep - 1)
        except OSError as error:
            raise TrainingFailed(
                f"update {updates}: the checkpoint could not be written "
                f"({error.strerror or error}); {self.last_good()}"
            ) from None
        self.written_updates = updates

    def last_good(self) -> str:
        """Where the last checkpoint is, in words, for messages that end a run."""
        if self.written_updates is None or not self.checkpoint_path.exists():
            return "no checkpoint was written"
        return f"the last good checkpoint is {self.checkpoint_path} (update {self.written_updates})"

    def quick_eval(
        self, arrays: dict[str, np.ndarray], fit: str | None = None
    ) -> dict[str, float]:
        from opeb_cli import evaluation
        from opeb_cli.skillset import Skillset

        skillset = Skillset.from_checkpoint(Checkpoint(self._meta({}), arrays))
        result = evaluation.quick_evaluate(
            skillset,
            self.config.logging.quick_eval_samples,
            self.config.seed,
            backend=self.config.backend,
            fit=fit or self.config.logging.quick_eval_fit,
        )
        return {"quick_nats": result.nats, "quick_stderr": result.stderr}

    def should_stop(self) -> bool:
        """Called after every update: advances the bar, then checks the time budget."""
        if self._progress is not None and self._task is not None:
            self._updates_done += 1
            self._progress.update(
                self._task, completed=self._updates_done, description=TRAINING
            )
        seconds = self.config.budget.seconds
        if self.stop_reason is None and seconds is not None:
            if self._seconds_before + time.monotonic() - self._started >= seconds:
                self.stop_reason = f"the time budget of {seconds:g} s ran out"
        return self.stop_reason is not None

    def interrupt(self, signum: int, frame: Any) -> None:
        """SIGINT and SIGTERM handler: the first asks to stop and checkpoint, the second aborts."""
        if signals.exit_code_of(self.stop_reason) is not None:
            raise KeyboardInterrupt
        self.stop_reason = reason = signals.reason_of(signum)
        self.console.print(
            f"{reason}: stopping after this update and writing the checkpoint "
            f"(press Ctrl-C again to abort without it)"
        )

    def _meta(self, counters: dict[str, Any]) -> dict[str, Any]:
        config = self.config
        return {
            "config": config.model_dump(mode="json"),
            "env": config.env,
            "backend": config.backend,
            "algo": config.algo,
            "estimator": config.estimator,
            "counters": jsonable(counters),
            "provenance": self.provenance,
        }


class FollowerHooks:
    """The hooks of a process other than process 0 in a run of several: it trains beside
    process 0 and writes nothing; process 0 decides when all stop (Ctrl-C, the time budget)."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.stop_reason: str | None = None

    def record(self, metrics: dict[str, Any]) -> None:
        pass

    def checkpoint(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        pass

    def quick_eval(
        self, arrays: dict[str, np.ndarray], fit: str | None = None
    ) -> dict[str, float]:
        return {}

    def should_stop(self) -> bool:
        return False

    def interrupt(self, signum: int, frame: Any) -> None:
        """SIGINT or SIGTERM (``torchrun`` and schedulers signal every process): wait for process
        0's decision; a second one aborts."""
        if signals.exit_code_of(self.stop_reason) is not None:
            raise KeyboardInterrupt
        self.stop_reason = signals.reason_of(signum)


def follow_training(
    config: Config, backend: Backend, out_dir: Path, resume: ResumePlan | None = None
) -> None:
    """Train as a process other than 0 of a run of several: the same updates, no files.

    ``out_dir`` was checked before the processes met (``opeb train``); process 0 has created it
    since, so it is not checked again here.
    """
    hooks = FollowerHooks(config)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signals.install(hooks.interrupt) if in_main_thread else None
    try:
        if resume is None:
            backend.train(config, hooks)
        else:
            backend.train(config, hooks, resume=resume.state)
    except KeyboardInterrupt:
        raise TrainingInterrupted(signals.exit_code_of(hooks.stop_reason) or 130) from None
    finally:
        signals.restore(previous)
    code = signals.exit_code_of(hooks.stop_reason)
    if code is not None:
        raise TrainingInterrupted(code)


def run_training(
    config: Config,
    backend: Backend,
    out_dir: Path,
    console: Console,
    resume: ResumePlan | None = None,
    tensorboard: bool = False,
) -> Path:
    """Train ``config`` with ``backend`` into ``out_dir`` (or continue ``resume`` in its folder).

    Returns the checkpoint's path. Ctrl-C raises :class:`TrainingInterrupted` after saying where
    the checkpoint is; a non-finite value raises ``FloatingPointError`` and a checkpoint that
    cannot be written :class:`TrainingFailed`, both naming the last good checkpoint. In a run of
    several processes this is process 0's part; the others run :func:`follow_training`.
    ``tensorboard``: also write the records as TensorBoard event files (:mod:`opeb_cli.tb_log`).
    """
    budget = f"{config.budget.updates} updates"
    if config.budget.seconds is not None:
        budget += f" or {config.budget.seconds:g} s"
    method = config.estimator if config.algo == "opeb" else config.algo
    what = f"{config.env} with {config.backend} ({method}, {budget})"
    if resume is None:
        lock = make_run_dir(out_dir, config)
        console.print(f"training {what} into {out_dir}", markup=False, highlight=False)
    else:
        if "resume" not in inspect.signature(backend.train).parameters:
            raise ConfigError(f"the {backend.name} backend cannot resume a run yet")
        out_dir = resume.run_dir
        lock = run_lock.acquire(out_dir)
        try:
            notes = _prepare_resume(resume)
        except BaseException:
            lock.release()
            raise
        _say(console, f"resuming {out_dir} at update {resume.updates}: training {what}")
        for note in notes:
            _say(console, f"  {note}")
    with lock:
        try:
            return _train_in(config, backend, out_dir, console, resume, tensorboard)
        except BaseException:
            if resume is None and not (out_dir / CHECKPOINT_NAME).exists():
                _remove_run_dir(out_dir)  # nothing to resume from: leave no half-made folder
            raise


def _prepare_resume(resume: ResumePlan) -> list[str]:
    """Check, under the lock, that the checkpoint is the one planned; make the folder ready."""
    if resume.fingerprint is not None and resume.fingerprint != file_fingerprint(
        resume.checkpoint_path
    ):
        raise RunDirError(
            f"{resume.checkpoint_path} changed while the resume was being planned (another "
            "training wrote it); run the command again"
        )
    try:
        return prepare_run_dir(resume)
    except OSError as error:
        raise RunDirError(
            f"run folder {str(resume.run_dir)!r} cannot be written ({error.strerror or error})"
        ) from None


def _train_in(
    config: Config,
    backend: Backend,
    out_dir: Path,
    console: Console,
    resume: ResumePlan | None,
    tensorboard: bool,
) -> Path:
    """The training itself, in a folder that is ready and locked (see :func:`run_training`)."""
    progress = TrainingProgress(console) if console.is_terminal else None
    again = f"continue with: opeb train --resume {out_dir}"
    in_main_thread = threading.current_thread() is threading.main_thread()
    with (out_dir / "metrics.jsonl").open("a", encoding="utf-8") as metrics:
        hooks = RunHooks(
            config, out_dir, metrics, console, progress, None if resume is None else resume.counters
        )
        provenance.write_run_json(out_dir, hooks.provenance, resumed=resume is not None)
        if tensorboard:
            from opeb_cli.tb_log import TensorBoardLog

            hooks.tensorboard = TensorBoardLog(out_dir, config.model_dump(mode="json"))
        previous = signals.install(hooks.interrupt) if in_main_thread else None
        try:
            with progress if progress is not None else nullcontext():
                if resume is None:
                    counters = backend.train(config, hooks)
                else:
                    counters = backend.train(config, hooks, resume=resume.state)
        except KeyboardInterrupt:
            _say(console, f"aborted by a second signal: {hooks.last_good()}; {again}")
            raise TrainingInterrupted(signals.exit_code_of(hooks.stop_reason) or 130) from None
        except FloatingPointError as error:
            raise error.__class__(f"{error}; {hooks.last_good()}") from None
        finally:
            signals.restore(previous)
            if hooks.tensorboard is not None:
                hooks.tensorboard.close()
    if not hooks.checkpoint_path.exists():
        raise RuntimeError(f"backend {backend.name!r} finished without writing a checkpoint")
    if hooks.stop_reason is not None:
        _say(console, f"stopped early: {hooks.stop_reason}")
    console.print(
        "updates {updates}, skills executed {skills}, primitive steps {steps}".format(
            updates=counters.get("updates", "?"),
            skills=counters.get("skills_executed", "?"),
            steps=counters.get("primitive_steps", "?"),
        ),
        highlight=False,
    )
    _say(console, f"checkpoint: {hooks.checkpoint_path}")
    code = signals.exit_code_of(hooks.stop_reason)
    if code is not None:
        _say(console, f"interrupted by {hooks.stop_reason}; {again}")
        raise TrainingInterrupted(code)
    return hooks.checkpoint_path


def _say(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True)
