"""``opeb train --seeds``: many training seeds in one command, one process per seed (or one).

``opeb train --seeds 0-9`` (also ``0,3,7`` and mixtures such as ``0-2,5``) trains each seed into
``RUN/seed-N/``, a normal run folder that every other command accepts (``opeb eval``, ``opeb
viz``, ``opeb train --resume RUN/seed-N``). ``RUN`` (``--out``, default as for one run) holds:

- ``seeds.json``: ``{"format": "opeb-seeds", "version": 1, "seeds": [...]}``, the seeds asked for;
- ``config.yaml``: the resolved config every seed shares (its ``seed`` key is the first seed's;
  each seed's own ``seed-N/config.yaml`` has its own);
- ``logs/seed-N.log``: what each seed's training process printed (appended to on resume).

Everything (the seed list, the config, the backend, the folder) is checked before a file is
written. Then each seed is trained by its own ``opeb train --config RUN/config.yaml --seed N
--out RUN/seed-N`` subprocess, at most ``os.cpu_count()`` of them at once, while this process
shows one line per seed (a live table on a terminal; a plain line per new record otherwise), read
from each seed's ``metrics.jsonl``.

Ctrl-C (SIGINT) is passed to every running seed, which stops after its current update and writes
its checkpoint; seeds not started yet are not started; the command exits with code 130. A second
Ctrl-C is passed on too (each seed then aborts, keeping its last checkpoint). SIGTERM does the same
(the seeds get SIGINT, so that each writes its checkpoint) and exits with code 143. The children
run in their own process group, so a terminal's Ctrl-C reaches them once, through this process.

``opeb train --resume RUN`` resumes every seed of ``seeds.json``: a seed whose checkpoint has its
whole budget is left alone, one with a checkpoint is resumed (``opeb train --resume RUN/seed-N``),
one without (never started, or killed before its first checkpoint) is trained from the start.
``--set budget.*``, ``logging.*`` and ``--backend`` apply to every seed (and to ``config.yaml``);
any other change is refused, as for one run.

``--vectorise`` (JAX backend, ``pathwise`` OPEB, an environment that runs under ``jit``) trains
the seeds in this one process instead, every step ``jax.vmap``-ed over a seed axis
(:mod:`opeb_cli.stacked_seeds`), into the same ``RUN/seed-N/`` folders; ``seeds.json`` then says
``"vectorise": true`` and ``opeb train --resume RUN`` resumes the seeds that way too (or, where
the resumed config cannot be stacked, e.g. ``--backend torch``, one process per seed, with a
note). ``--vectorise`` with anything that cannot be stacked (torch, the per-parameter estimator,
a baseline, a host-only Gymnasium environment) is refused with one line before anything is
written. It is not the default. Measured with ``python benchmarks/seeds_speed.py`` (four-rooms,
100 updates, on 2 cores loaded by other trainings), the vectorised command took 1.93 (2 seeds)
and 1.83 (4 seeds) times less wall time than the processes, because it compiles once; but once
compiled the processes trained 2.1 to 2.5 times as many seed-updates per second (the stack runs
on about one core), so for the presets' 2,000 updates one process per core is faster
(``docs/evaluation.md``).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
from pydantic import ValidationError
from rich.console import Console
from rich.live import Live
from rich.table import Table

import environments
from environments import plugins
from opeb_cli import preflight, run_lock, stacked_seeds
from opeb_cli.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from opeb_cli.config import Config
from opeb_cli.resolve import (
    ConfigError,
    deep_merge,
    describe_validation_error,
    parse_sets,
    read_config_file,
)
from opeb_cli.resume import ResumePlan, resumed_config, write_atomically
from opeb_cli.training import (
    CHECKPOINT_NAME,
    RunDirError,
    TrainingFailed,
    TrainingInterrupted,
    default_run_dir,
    make_run_dir,
)

MANIFEST = "seeds.json"
FORMAT = "opeb-seeds"
VERSION = 1
SHARED_CONFIG = "config.yaml"
VECTORISE = "vectorise"  # seeds.json: true when the seeds train on one seed axis
LOGS = "logs"
MAX_SEEDS = 1000
MAX_SEED = 2**32 - 1
SEED_FOLDER = re.compile(r"seed-(0|[1-9][0-9]*)")
SHOWN = ("reward", "log_q", "kl_replay", "quick_nats")
# What a seed folder that never wrote a checkpoint may hold and still be trained from the start.
UNSTARTED = {"config.yaml", "metrics.jsonl", "run.json", run_lock.LOCK_NAME}
POLL_SECONDS = 0.2


def parse_seeds(text: str) -> list[int]:
    """``"0-2,5"`` -> ``[0, 1, 2, 5]``; one :class:`ConfigError` line for anything else.

    Items are separated by commas; each is a seed ``N`` or an inclusive range ``A-B`` with
    ``A <= B``. Seeds are whole numbers from 0 to 2**32 - 1, each at most once, at most
    :data:`MAX_SEEDS` in all.
    """
    where = f"--seeds {text!r}"
    items = text.split(",")
    if not text.strip() or any(not item.strip() for item in items):
        raise ConfigError(f"{where}: expected seeds such as 0-9, 0,3,7 or 0-2,5 (an item is empty)")
    seeds: list[int] = []
    for item in (item.strip() for item in items):
        match = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", item)
        if match is None:
            problem = "negative" if item.startswith("-") else "not a whole number or range A-B"
            raise ConfigError(f"{where}: {item!r} is {problem}; seeds are whole numbers >= 0")
        low = int(match.group(1))
        high = low if match.group(2) is None else int(match.group(2))
        if high < low:
            raise ConfigError(f"{where}: the range {item!r} is reversed; write {high}-{low}")
        if high > MAX_SEED:
            raise ConfigError(f"{where}: seed {high} is above the largest seed, {MAX_SEED}")
        if len(seeds) + high - low + 1 > MAX_SEEDS:
            raise ConfigError(f"{where}: more than {MAX_SEEDS} seeds")
        seeds.extend(range(low, high + 1))
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            raise ConfigError(f"{where}: seed {seed} is given twice")
        seen.add(seed)
    return seeds


def seed_dir(run: Path, seed: int) -> Path:
    return run / f"seed-{seed}"


def is_multi_seed(path: Path) -> bool:
    """Whether ``path`` is a folder of seeds: no ``run.ckpt`` of its own, and a ``seeds.json``
    or at least one ``seed-N/run.ckpt``."""
    if not path.is_dir() or (path / CHECKPOINT_NAME).exists():
        return False
    return (path / MANIFEST).is_file() or bool(trained_seeds(path))


def trained_seeds(run: Path) -> list[tuple[int, Path]]:
    """``(seed, folder)`` of every ``seed-N`` folder of ``run`` that holds a checkpoint, by seed."""
    found = []
    for child in run.iterdir() if run.is_dir() else []:
        match = SEED_FOLDER.fullmatch(child.name)
        if match and (child / CHECKPOINT_NAME).is_file():
            found.append((int(match.group(1)), child))
    return sorted(found)


def read_manifest(run: Path) -> list[int]:
    """The seeds listed in ``run/seeds.json``; :class:`RunDirError` if it is missing or bad."""
    path = run / MANIFEST
    try:
        data = json.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise RunDirError(f"{str(run)!r} is not a multi-seed run folder (no {MANIFEST})") from None
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunDirError(f"{str(path)!r} cannot be read: {error}") from None
    seeds = data.get("seeds") if isinstance(data, dict) else None
    valid = (
        isinstance(data, dict)
        and data.get("format") == FORMAT
        and data.get("version") == VERSION
        and isinstance(seeds, list)
        and seeds
        and all(type(seed) is int and 0 <= seed <= MAX_SEED for seed in seeds)
        and len(set(seeds)) == len(seeds)
    )
    if not valid:
        raise RunDirError(f"{str(path)!r} is not a valid {FORMAT} manifest of version {VERSION}")
    return list(seeds)


@dataclass
class Job:
    """One seed's training process and what is shown of it."""

    seed: int
    folder: Path
    args: list[str]
    total: int
    state: str = "waiting"
    process: subprocess.Popen[bytes] | None = None
    signalled: int = 0
    offset: int = 0
    latest: dict[str, Any] = field(default_factory=dict)
    started: float | None = None
    ended: float | None = None


def child_command() -> list[str]:
    """The command line that starts ``opeb`` in a child process (tests replace it)."""
    return [sys.executable, "-m", "opeb_cli"]


def parallel_jobs(count: int) -> int:
    """How many seeds train at once: one per CPU core, at most ``count``."""
    return max(1, min(count, os.cpu_count() or 1))


def refuse_combinations(
    *,
    seeds: str | None,
    seed: int | None,
    resume: Path | None,
    flags: tuple[Any, ...],
) -> None:
    """One :class:`ConfigError` line for options that do not go with ``--seeds``."""
    if seeds is not None and seed is not None:
        raise ConfigError("--seeds and --seed: give one of them (--seeds 0-9 trains ten seeds)")
    if seeds is not None and resume is not None:
        raise ConfigError(
            "--resume continues the seeds its folder already has; drop --seeds "
            "(resume one seed with --resume RUN/seed-N)"
        )
    if resume is not None and seed is not None:
        raise ConfigError(
            f"--resume {str(resume)!r} resumes every seed of a multi-seed folder; drop --seed "
            "(resume one seed with --resume RUN/seed-N)"
        )
    if any(value is not None for value in flags):
        raise ConfigError(
            "several seeds train as one process each; drop --coordinator, --num-processes and "
            "--process-id (train one seed across processes with --seed)"
        )


def _refuse_distributed_environment(backend: str) -> None:
    from opeb_cli import distributed

    if distributed.resolve(backend).count > 1:
        names = ", ".join(distributed.VARIABLES.get(backend, distributed.VARIABLES["jax"])[1:])
        raise ConfigError(
            f"several seeds train as one process each, not as a run of several processes; "
            f"unset {names}"
        )


def train_seeds(
    seeds_text: str,
    *,
    env: str | None,
    backend: str | None,
    algo: str | None,
    preset: str | None,
    config_file: Path | None,
    sets: list[str],
    out: Path | None,
    console: Console,
    child_flags: Sequence[str] = (),
    vectorise: bool = False,
) -> None:
    """``opeb train --seeds``: check everything, write ``RUN``'s files, train every seed.

    ``vectorise``: train the seeds in this process on one seed axis (:mod:`opeb_cli.stacked_seeds`)
    instead of one process per seed.
    """
    import backends
    from opeb_cli.algos import check_backend
    from opeb_cli.resolve import resolve_config

    seeds = parse_seeds(seeds_text)
    config = resolve_config(env, preset, config_file, sets, seeds[0], backend, algo)
    check_backend(config)
    if vectorise:
        stacked_seeds.check_supported(config)
    preflight.check_fits(config, environments.get_environment(config.env))
    backends.get_backend(config.backend).check()
    _refuse_distributed_environment(config.backend)
    run = out if out is not None else default_run_dir(config)
    passed_on = [*_trust_args(config.env), *child_flags]  # added to every seed's opeb train
    with make_run_dir(run, config):  # RUN/config.yaml is the shared config; one parent per RUN
        manifest: dict[str, Any] = {"format": FORMAT, "version": VERSION, "seeds": seeds}
        if vectorise:
            manifest[VECTORISE] = True
        (run / MANIFEST).write_text(json.dumps(manifest) + "\n", "utf-8")
        if vectorise:
            plans = [
                stacked_seeds.SeedPlan(seed, seed_dir(run, seed), _seed_config(run, seed))
                for seed in seeds
            ]
            _say(console, f"training seeds {seeds_text} ({len(seeds)}) of {config.env} into "
                          f"{run}, in this process on one seed axis")  # fmt: skip
            stacked_seeds.train_stacked(plans, run, console, "--tensorboard" in child_flags)
            return
        total = config.budget.updates
        jobs = [
            Job(seed, seed_dir(run, seed), [*_fresh_args(run, seed), *passed_on], total)
            for seed in seeds
        ]
        _say(console, f"training seeds {seeds_text} ({len(seeds)}) of {config.env} into {run}, "
                      f"{parallel_jobs(len(jobs))} at a time")  # fmt: skip
        run_jobs(jobs, run, console)


def _trust_args(env: str) -> list[str]:
    """What a seed's own ``opeb train`` needs to build ``env``: this process checks that the
    user allowed its code (``--env`` or ``--trust-env``, or no code at all), then passes the
    permission on, since the child reads the spec back from ``RUN/config.yaml``."""
    environments.get_environment(env)  # UntrustedEnvironmentError here, before any seed starts
    needs_code = plugins.module_to_import(plugins.parse_spec(env).base) is not None
    return ["--trust-env"] if needs_code else []


def _seed_config(run: Path, seed: int) -> Config:
    """The config a seed's own ``opeb train --config RUN/config.yaml --seed N`` would train."""
    from opeb_cli.resolve import resolve_config

    return resolve_config(None, None, run / SHARED_CONFIG, [], seed, None, None)


def manifest_vectorises(run: Path) -> bool:
    """Whether ``run/seeds.json`` says its seeds were trained on one seed axis."""
    try:
        data = json.loads((run / MANIFEST).read_text("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(data, dict) and data.get(VECTORISE) is True


def _fresh_args(run: Path, seed: int) -> list[str]:
    """A seed trained from the start: the shared config with its own seed, into its folder."""
    args = ["train", "--config", str(run / SHARED_CONFIG), "--seed", str(seed)]
    return args + ["--out", str(seed_dir(run, seed))]


def _is_complete(checkpoint: Checkpoint, sets: list[str]) -> bool:
    """Whether a seed's checkpoint already has its (possibly extended) budget."""
    merged = deep_merge(checkpoint.config, parse_sets(sets))
    budget = merged.get("budget") if isinstance(merged.get("budget"), dict) else {}
    updates, seconds = budget.get("updates"), budget.get("seconds")
    counters = checkpoint.counters
    done = counters.get("updates", 0)
    spent = counters.get("train_seconds", 0.0)
    if type(updates) is int and isinstance(done, int) and done >= updates:
        return True
    return isinstance(seconds, int | float) and isinstance(spent, int | float) and spent >= seconds


def _leftovers(folder: Path) -> list[Path]:
    """What a seed folder without a checkpoint holds; :class:`RunDirError` if it holds more than
    a killed first attempt leaves (its config, records, partial checkpoint writes)."""
    if not folder.exists():
        return []
    if not folder.is_dir():
        raise RunDirError(f"{str(folder)!r} is not a folder; move it away to train the seed")
    from opeb_cli import history

    found, kept = [], folder / history.FOLDER
    for path in sorted(folder.iterdir()):
        partial = path.name.startswith(".tmp-") and path.is_file()
        if path.name in UNSTARTED or partial:
            found.append(path)
        elif (
            path == kept
            and path.is_dir()
            and all(inner.name.startswith(".tmp-") for inner in path.iterdir())
        ):
            found += [*path.iterdir(), path]
        else:
            raise RunDirError(
                f"{str(folder)!r} has no {CHECKPOINT_NAME} but holds {path.name!r}; move it "
                "away to train the seed from the start"
            )
    return found


def _clear(paths: list[Path]) -> None:
    for path in paths:
        if path.is_dir():
            path.rmdir()
        else:
            path.unlink(missing_ok=True)


def resume_seeds(
    run: Path,
    *,
    sets: list[str],
    env: str | None,
    backend: str | None,
    algo: str | None,
    preset: str | None,
    config_file: Path | None,
    out: Path | None,
    console: Console,
    child_flags: Sequence[str] = (),
    vectorise: bool = False,
) -> None:
    """``opeb train --resume RUN`` on a multi-seed folder: resume or start every unfinished seed.

    The seeds train on one seed axis with ``vectorise``, or when ``seeds.json`` says they did
    (then, where the resumed config cannot, one process per seed, with a note).
    """
    from opeb_cli.algos import check_backend
    from opeb_cli.resume import plan_resume

    for option, value in (("--preset", preset), ("--config", config_file), ("--out", out)):
        if value is not None:
            raise ConfigError(
                f"--resume continues every seed with its own config in its own folder; drop "
                f"{option} (change budget.* or logging.* with --set)"
            )
    seeds = read_manifest(run)
    shared_path = run / SHARED_CONFIG
    try:
        shared = Config.model_validate(read_config_file(shared_path))
    except ValidationError as error:
        problem = describe_validation_error(error)
        raise RunDirError(f"{str(shared_path)!r} is not a valid config: {problem}") from None
    if algo is not None and algo != shared.algo:
        raise ConfigError(
            f"--algo {algo}: the seeds were trained with --algo {shared.algo}, and a resumed run "
            "keeps its algorithm"
        )
    if env is not None and env != shared.env:
        raise ConfigError(f"--env {env}: the seeds of {str(run)!r} train {shared.env!r}")
    updated = resumed_config(shared, sets, {"backend": backend} if backend is not None else {})
    check_backend(updated)
    if vectorise:
        stacked_seeds.check_supported(updated)
    elif manifest_vectorises(run):
        reason = stacked_seeds.refusal(updated)
        vectorise = reason is None
        if reason is not None:
            _say(console, f"note: the seeds trained on one seed axis; now {reason}, so each "
                          "trains in its own process")  # fmt: skip
    passed_on = [*_trust_args(updated.env), *child_flags]  # added to every seed's opeb train
    jobs: list[Job] = []
    plans: dict[int, ResumePlan] = {}
    complete: list[int] = []
    leftovers: list[Path] = []
    for seed in seeds:
        folder = seed_dir(run, seed)
        if not (folder / CHECKPOINT_NAME).exists():
            leftovers += _leftovers(folder)
            jobs.append(
                Job(seed, folder, [*_fresh_args(run, seed), *passed_on], updated.budget.updates)
            )
            continue
        checkpoint = load_checkpoint(folder)
        if _is_complete(checkpoint, sets):
            complete.append(seed)
            continue
        plan = plan_resume(folder, sets, env=env, backend=backend)
        if plan.config.algo != shared.algo:
            raise ConfigError(f"{str(folder)!r} was trained with --algo {plan.config.algo}")
        check_backend(plan.config)
        args = ["train", "--resume", str(folder)]
        args += [item for value in sets for item in ("--set", value)]
        args += ["--backend", backend] if backend is not None else []
        args += passed_on
        jobs.append(Job(seed, folder, args, plan.config.budget.updates))
        plans[seed] = plan
    if not jobs:
        raise ConfigError(
            f"every seed of {str(run)!r} already has its whole budget; extend them with "
            "--set budget.updates=N"
        )
    import backends

    backends.get_backend(updated.backend).check()
    _refuse_distributed_environment(updated.backend)
    # Checked: now the folder changes, under its lock (one parent per RUN; each seed's own
    # opeb train locks its seed folder). config.yaml carries the new budget to the seeds that
    # start from the beginning (they read it, with their own --seed).
    with run_lock.acquire(run):
        _clear(leftovers)
        if updated != shared:
            text = yaml.safe_dump(updated.model_dump(mode="json"), sort_keys=False)
            write_atomically(shared_path, text)
        if complete:
            _say(console, f"seeds already complete, left as they are: {_listing(complete)}")
        _say(console, f"resuming {len(jobs)} seed(s) of {run}: {_listing([j.seed for j in jobs])}")
        if not vectorise:
            run_jobs(jobs, run, console)
            return
        stacked = [
            stacked_seeds.SeedPlan(job.seed, job.folder, plans[job.seed].config, plans[job.seed])
            if job.seed in plans
            else stacked_seeds.SeedPlan(job.seed, job.folder, _seed_config(run, job.seed))
            for job in jobs
        ]
        stacked_seeds.train_stacked(stacked, run, console, "--tensorboard" in child_flags)


def _listing(seeds: list[int]) -> str:
    return ", ".join(str(seed) for seed in seeds)


class _Stop:
    """What the signal handler saw: how many signals, and whether one was SIGTERM."""

    def __init__(self) -> None:
        self.count = 0
        self.signum = signal.SIGINT
        self.announced = 0

    def handle(self, signum: int, frame: Any) -> None:
        self.count += 1
        self.signum = signal.Signals(signum)


def run_jobs(jobs: list[Job], run: Path, console: Console) -> None:
    """Train every job, :func:`parallel_jobs` at once; raise as one run would when they end.

    Raises :class:`TrainingInterrupted` after Ctrl-C (exit 130), ``typer.Exit(143)`` after
    SIGTERM and :class:`TrainingFailed` (exit 1) when a seed's process failed.
    """
    logs = run / LOGS
    logs.mkdir(parents=True, exist_ok=True)
    parallel = parallel_jobs(len(jobs))
    stop = _Stop()
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = {}
    if in_main_thread:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, stop.handle)
    live = None
    if console.is_terminal:
        live = Live(_table(jobs), console=console, refresh_per_second=4)
    handles: dict[int, IO[bytes]] = {}
    try:
        with live if live is not None else _NoLive():
            while True:
                running = [job for job in jobs if job.state == "training"]
                waiting = [job for job in jobs if job.state == "waiting"]
                if stop.count > stop.announced:
                    _announce(console, stop)
                while not stop.count and waiting and len(running) < parallel:
                    job = waiting.pop(0)
                    handles[job.seed] = _start(job, logs)
                    running.append(job)
                    if live is None:
                        _say(console, f"seed {job.seed}: started ({' '.join(job.args[1:])})")
                for job in running:
                    while job.signalled < stop.count and job.process is not None:
                        try:
                            job.process.send_signal(signal.SIGINT)
                        except ProcessLookupError:
                            pass
                        job.signalled += 1
                    changed = _read_records(job)
                    code = job.process.poll() if job.process is not None else None
                    if code is not None:
                        _read_records(job)
                        _finish(job, code)
                        handles.pop(job.seed).close()
                        if live is None:
                            _say(console, f"seed {job.seed}: {_outcome(job)}")
                    elif changed and live is None:
                        _say(console, f"seed {job.seed}: {_progress(job)}")
                if live is not None:
                    live.update(_table(jobs))
                if not running and (stop.count or not waiting):
                    break
                time.sleep(POLL_SECONDS)
    finally:
        for job in jobs:  # an exception here: leave no seed running unseen
            if job.state == "training" and job.process is not None and job.process.poll() is None:
                job.process.send_signal(signal.SIGINT)
                job.process.wait()
        for handle in handles.values():
            handle.close()
        if in_main_thread:
            for signum, handler in previous.items():
                signal.signal(signum, handler or signal.SIG_DFL)
    _conclude(jobs, run, console, stop)


class _NoLive:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> None:
        return None


def _announce(console: Console, stop: _Stop) -> None:
    stop.announced = stop.count
    if stop.signum == signal.SIGTERM:
        _say(console, "SIGTERM: every running seed gets Ctrl-C (SIGINT) and writes its checkpoint; "
                      "no further seed starts")  # fmt: skip
    elif stop.count == 1:
        _say(
            console,
            "Ctrl-C: every running seed stops after its current update and writes its "
            "checkpoint; no further seed starts (press Ctrl-C again to abort them)",
        )
    else:
        _say(console, "Ctrl-C again: every running seed aborts, keeping its last checkpoint")


def _start(job: Job, logs: Path) -> IO[bytes]:
    log = (logs / f"seed-{job.seed}.log").open("ab")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    job.process = subprocess.Popen(
        [*child_command(), *job.args],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        process_group=0,
    )
    job.state = "training"
    job.started = time.monotonic()
    return log


def _read_records(job: Job) -> bool:
    """Take in the complete new records of the job's ``metrics.jsonl``; whether there were any."""
    path = job.folder / "metrics.jsonl"
    try:
        size = path.stat().st_size
        if size < job.offset:  # cut back by a resume
            job.offset = 0
        with path.open("rb") as stream:
            stream.seek(job.offset)
            chunk = stream.read()
    except OSError:
        return False
    end = chunk.rfind(b"\n") + 1
    if end == 0:
        return False
    job.offset += end
    for line in chunk[:end].splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict):
            job.latest.update(record)
    return True


def _finish(job: Job, code: int) -> None:
    job.ended = time.monotonic()
    stopped = (130, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM)
    if code == 0:
        job.state = "done"
    elif code == 130 or (job.signalled and code in stopped):
        # A seed signalled before its training began (still starting up) ends without a
        # checkpoint of its own; it starts from the beginning on resume.
        job.state = "interrupted"
    elif code < 0:
        job.state = f"killed by {signal.Signals(-code).name}"
    else:
        job.state = f"failed (exit {code})"


def _progress(job: Job) -> str:
    updates = job.latest.get("updates", 0)
    shown = "  ".join(
        f"{key} {job.latest[key]:.4g}"
        for key in SHOWN
        if isinstance(job.latest.get(key), int | float)
    )
    return f"update {updates}/{job.total}  {shown}".rstrip()


def _outcome(job: Job) -> str:
    """How a seed's process ended, with its checkpoint's update count (not its last record's)."""
    path = job.folder / CHECKPOINT_NAME
    try:
        updates = load_checkpoint(path).counters.get("updates", "?")
    except CheckpointError:
        return f"{job.state}; no checkpoint"
    return f"{job.state} at update {updates}/{job.total}; checkpoint {path}"


def _table(jobs: list[Job]) -> Table:
    table = Table("seed", "state", "updates", *SHOWN, "time")
    now = time.monotonic()
    for job in jobs:
        values = [
            f"{job.latest[key]:.4g}" if isinstance(job.latest.get(key), int | float) else ""
            for key in SHOWN
        ]
        seconds = "" if job.started is None else f"{(job.ended or now) - job.started:.0f} s"
        updates = f"{job.latest.get('updates', 0)}/{job.total}"
        table.add_row(str(job.seed), job.state, updates, *values, seconds)
    return table


def _conclude(jobs: list[Job], run: Path, console: Console, stop: _Stop) -> None:
    failed = [job for job in jobs if job.state.startswith(("failed", "killed"))]
    for job in failed:
        tail = _log_tail(run / LOGS / f"seed-{job.seed}.log")
        _say(console, f"seed {job.seed} {job.state}; the end of {run / LOGS}/seed-{job.seed}.log:")
        for line in tail:
            _say(console, f"  {line}")
    done = [job.seed for job in jobs if job.state == "done"]
    if done:
        _say(console, f"seeds done: {_listing(done)} (each in {run}/seed-N)")
    if stop.count:
        stopped = [job.seed for job in jobs if job.state != "done"]
        _say(console, f"seeds not finished: {_listing(stopped)}; continue with: opeb train "
                      f"--resume {run}")  # fmt: skip
        if stop.signum == signal.SIGTERM:
            import typer

            raise typer.Exit(128 + signal.SIGTERM)
        raise TrainingInterrupted
    if failed:
        raise TrainingFailed(
            f"seed(s) {_listing([job.seed for job in failed])} of {run} failed (see "
            f"{run / LOGS}); continue with: opeb train --resume {run}"
        )


def _log_tail(path: Path, lines: int = 5) -> list[str]:
    try:
        text = path.read_text("utf-8", errors="replace")
    except OSError:
        return []
    return text.rstrip().splitlines()[-lines:]


def _say(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True)
