"""``opeb train --seeds LIST --vectorise``: the seeds trained in this one process, on a seed axis.

Instead of one ``opeb train`` process per seed (:mod:`opeb_cli.seeds`), the seeds' states are
stacked and every step is one jitted computation ``jax.vmap``-ed over them
(:mod:`backends.jax.seed_stack`, :mod:`backends.seed_loop`). The folders are the same: each seed
trains into ``RUN/seed-N/``, a normal run folder (its own ``config.yaml``, ``metrics.jsonl``,
``run.json``, ``run.ckpt``, ``checkpoints/`` and lock) written through that seed's own
:class:`~opeb_cli.training.RunHooks`, with its quick evaluations and checkpoints when its single
run would have them; what a seed's own process would print goes to ``RUN/logs/seed-N.log``.

Seeds resumed together must be at the same update count: resumed seeds are grouped by their
checkpoint's count (seeds stopped together are at the same one) and the groups train one after
the other. The first Ctrl-C or SIGTERM stops every seed after its current update and writes its
checkpoint; no further group starts; the command exits with code 130 (143). A second one aborts,
keeping each seed's last checkpoint. A seed whose values become non-finite ends with its last good
checkpoint while the others go on; the command then exits with code 1.

Only the JAX backend's ``pathwise`` OPEB on an environment that runs under ``jit`` is stacked;
:func:`refusal` says why anything else is not.
"""

from __future__ import annotations

import itertools
import threading
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from rich.console import Console
from rich.live import Live

from opeb_cli import provenance, run_lock, signals
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError
from opeb_cli.resume import ResumePlan
from opeb_cli.training import (
    CHECKPOINT_NAME,
    RunHooks,
    TrainingFailed,
    TrainingInterrupted,
    _prepare_resume,
    _remove_run_dir,
    make_run_dir,
)

LOGS = "logs"


@dataclass
class SeedPlan:
    """One seed to train: its folder, its config and, when it continues one, its checkpoint."""

    seed: int
    folder: Path
    config: Config
    resume: ResumePlan | None = None

    @property
    def updates(self) -> int:
        return 0 if self.resume is None else self.resume.updates


def refusal(config: Config) -> str | None:
    """Why ``config``'s seeds cannot be trained on a seed axis; ``None`` when they can."""
    if config.backend != "jax":  # decided before JAX is imported
        return f"the {config.backend} backend trains one seed per process"
    from backends.jax.seed_stack import unsupported

    return unsupported(config)


def check_supported(config: Config) -> None:
    """One :class:`ConfigError` line when ``--vectorise`` does not apply to ``config``."""
    reason = refusal(config)
    if reason is not None:
        raise ConfigError(
            f"--vectorise trains the JAX backend's pathwise OPEB seeds on one seed axis; {reason} "
            "(drop --vectorise to train one process per seed)"
        )


class _SeedHooks(RunHooks):
    """A seed's :class:`RunHooks` that also tells the shared display about each record."""

    def __init__(self, *args: Any, shown: dict[str, Any], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.shown = shown

    def record(self, metrics: dict[str, Any]) -> None:
        super().record(metrics)
        self.shown.update(metrics)


class _Stop:
    """The signals seen: the first stops every seed's hooks at the next :meth:`deliver`, the
    second aborts.

    The handler only notes the signal: it runs between any two lines of the seed loop, and
    stopping the hooks there would stop the seeds asked after it one update before those asked
    before it.
    """

    def __init__(self, console: Console) -> None:
        self.console = console
        self.count = 0
        self.signum = 0
        self.hooks: list[RunHooks] = []

    def handle(self, signum: int, frame: Any) -> None:
        self.count += 1
        self.signum = signum
        if self.count > 1:
            raise KeyboardInterrupt
        _say(self.console, f"{signals.reason_of(signum)}: every seed stops after this update and "
                           "writes its checkpoint (press Ctrl-C again to abort them)")  # fmt: skip

    def deliver(self) -> None:
        """Stop every seed's hooks not yet stopped by a signal, if one was seen."""
        if not self.count:
            return
        for hooks in self.hooks:
            if signals.exit_code_of(hooks.stop_reason) is None:
                hooks.interrupt(self.signum, None)

    @property
    def code(self) -> int:
        return dict(signals.STOPS).get(self.signum, ("", 130))[1] if self.count else 0


def train_stacked(plans: list[SeedPlan], run: Path, console: Console, tensorboard: bool) -> None:
    """Train every plan's seed on one seed axis, group by group; raise as one run would.

    Raises :class:`TrainingInterrupted` (exit 130 or 143) after a signal and
    :class:`TrainingFailed` (exit 1) when a seed failed.
    """
    for plan in plans:
        check_supported(plan.config)
    (run / LOGS).mkdir(parents=True, exist_ok=True)
    stop = _Stop(console)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signals.install(stop.handle) if in_main_thread else None
    shown = {plan.seed: {} for plan in plans}
    state = {plan.seed: "waiting" for plan in plans}
    failures: dict[int, str] = {}

    def group_key(plan: SeedPlan) -> tuple[bool, int, int]:
        return plan.resume is not None, plan.updates, plan.config.budget.updates

    groups = [list(g) for _, g in itertools.groupby(sorted(plans, key=group_key), group_key)]
    try:
        for group in groups:
            if stop.count:
                break
            seeds = ", ".join(str(plan.seed) for plan in group)
            _say(console, f"training seeds {seeds} on one seed axis from update {group[0].updates}")
            _train_group(group, run, console, tensorboard, stop, shown, state, failures)
    except KeyboardInterrupt:
        _say(console, f"aborted by a second signal: each seed keeps its last checkpoint; "
                      f"continue with: opeb train --resume {run}")  # fmt: skip
        raise TrainingInterrupted(stop.code or 130) from None
    finally:
        signals.restore(previous)
    _conclude(plans, run, console, stop, state, failures)


def _train_group(
    group: list[SeedPlan],
    run: Path,
    console: Console,
    tensorboard: bool,
    stop: _Stop,
    shown: dict[int, dict[str, Any]],
    state: dict[int, str],
    failures: dict[int, str],
) -> None:
    """One group of seeds at the same update count, each in its locked folder."""
    from backends.jax.learner import Learner
    from backends.jax.seed_stack import SeedStack
    from backends.seed_loop import run_seed_loop

    with ExitStack() as opened:
        hooks: list[RunHooks] = []
        for plan in group:
            hooks.append(_open_seed(plan, run, tensorboard, shown[plan.seed], opened))
        stop.hooks = hooks
        stop.deliver()  # a signal while the folders were made
        learners = []
        for plan, seed_hooks in zip(group, hooks):
            learner = Learner(plan.config)
            if plan.resume is not None:
                note = learner.restore(plan.resume.state.arrays, plan.resume.counters)
                if note is not None:
                    _say(seed_hooks.console, f"  resuming from {note}")
            learners.append(learner)
            state[plan.seed] = "training"
        live = _live(console, group, shown, state)
        stack = SeedStack(learners)
        del learners  # the stack holds the states now
        try:
            with live if live is not None else ExitStack():
                outcomes = run_seed_loop(
                    _Shown(stack, live, console, group, shown, state),
                    group[0].config,
                    hooks,
                    resumed=group[0].resume is not None,
                    seeds=[plan.seed for plan in group],
                    before_checks=stop.deliver,
                )
        finally:
            stop.hooks = []
        for plan, seed_hooks, outcome in zip(group, hooks, outcomes):
            if outcome.error is not None:
                state[plan.seed] = "failed"
                failures[plan.seed] = f"{outcome.error}; {seed_hooks.last_good()}"
                _say(seed_hooks.console, f"error: training stopped: {failures[plan.seed]}")
            elif outcome.counters["updates"] >= plan.config.budget.updates:
                state[plan.seed] = "done"
            else:
                state[plan.seed] = "interrupted"
            updates = outcome.counters.get("updates", "?")
            _say(seed_hooks.console, f"{state[plan.seed]} at update {updates}; checkpoint: "
                                     f"{seed_hooks.checkpoint_path}")  # fmt: skip
            if live is None:
                _say(console, f"seed {plan.seed}: {state[plan.seed]} at update {updates}/"
                              f"{plan.config.budget.updates}")  # fmt: skip


def _open_seed(
    plan: SeedPlan,
    run: Path,
    tensorboard: bool,
    shown: dict[str, Any],
    opened: ExitStack,
) -> RunHooks:
    """Make or prepare the seed's folder under its lock; its hooks, writing into it."""
    if plan.resume is None:
        opened.enter_context(make_run_dir(plan.folder, plan.config))
        opened.callback(_remove_if_unstarted, plan.folder)  # at the end, before the lock goes
    else:
        lock = run_lock.acquire(plan.folder)
        opened.enter_context(lock)
        _prepare_resume(plan.resume)
    log: IO[str] = opened.enter_context((run / LOGS / f"seed-{plan.seed}.log").open("a"))
    seed_console = Console(file=log, width=120, force_terminal=False, no_color=True)
    config = plan.config
    method = f"{config.env} with jax (pathwise, {config.budget.updates} updates)"
    if plan.resume is None:
        _say(seed_console, f"training {method} into {plan.folder} (on a seed axis)")
    else:
        _say(seed_console, f"resuming {plan.folder} at update {plan.updates}: training {method} "
                           "(on a seed axis)")  # fmt: skip
    metrics = opened.enter_context((plan.folder / "metrics.jsonl").open("a", encoding="utf-8"))
    counters = None if plan.resume is None else plan.resume.counters
    hooks = _SeedHooks(config, plan.folder, metrics, seed_console, None, counters, shown=shown)
    provenance.write_run_json(plan.folder, hooks.provenance, resumed=plan.resume is not None)
    if tensorboard:
        from opeb_cli.tb_log import TensorBoardLog

        hooks.tensorboard = TensorBoardLog(plan.folder, config.model_dump(mode="json"))
        opened.callback(hooks.tensorboard.close)
    return hooks


def _remove_if_unstarted(folder: Path) -> None:
    """As a single run does: a new seed folder that never got a checkpoint is removed."""
    if not (folder / CHECKPOINT_NAME).exists():
        _remove_run_dir(folder)


class _Shown:
    """The stack, with the shared display refreshed after every step."""

    def __init__(self, stack: Any, live: Live | None, console: Console, group, shown, state):
        self._stack, self._live, self._console = stack, live, console
        self._group, self._shown, self._state = group, shown, state
        self._said = {plan.seed: 0 for plan in group}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stack, name)

    def __len__(self) -> int:
        return len(self._stack)

    def step(self) -> list[Any]:
        results = self._stack.step()
        if self._live is not None:
            self._live.update(_table(self._group, self._shown, self._state))
        else:
            for plan in self._group:
                row = self._shown[plan.seed]
                if row.get("updates", 0) > self._said[plan.seed]:
                    self._said[plan.seed] = row["updates"]
                    _say(self._console, f"seed {plan.seed}: {_progress(row, plan)}")
        return results


def _live(console: Console, group, shown, state) -> Live | None:
    if not console.is_terminal:
        return None
    return Live(_table(group, shown, state), console=console, refresh_per_second=4)


def _table(group: list[SeedPlan], shown: dict[int, dict[str, Any]], state: dict[int, str]):
    from rich.table import Table

    from opeb_cli.seeds import SHOWN

    table = Table("seed", "state", "updates", *SHOWN)
    for plan in group:
        row = shown[plan.seed]
        values = [f"{row[key]:.4g}" if isinstance(row.get(key), int | float) else ""
                  for key in SHOWN]  # fmt: skip
        updates = f"{row.get('updates', plan.updates)}/{plan.config.budget.updates}"
        table.add_row(str(plan.seed), state[plan.seed], updates, *values)
    return table


def _progress(row: dict[str, Any], plan: SeedPlan) -> str:
    from opeb_cli.seeds import SHOWN

    shown = "  ".join(
        f"{key} {row[key]:.4g}" for key in SHOWN if isinstance(row.get(key), int | float)
    )
    return f"update {row.get('updates', 0)}/{plan.config.budget.updates}  {shown}".rstrip()


def _conclude(
    plans: list[SeedPlan],
    run: Path,
    console: Console,
    stop: _Stop,
    state: dict[int, str],
    failures: dict[int, str],
) -> None:
    for seed, message in failures.items():
        _say(console, f"seed {seed} failed: {message}")
    done = [plan.seed for plan in plans if state[plan.seed] == "done"]
    if done:
        _say(console, f"seeds done: {_listing(done)} (each in {run}/seed-N)")
    unfinished = [plan.seed for plan in plans if state[plan.seed] not in ("done", "failed")]
    if stop.count and unfinished:
        _say(console, f"seeds not finished: {_listing(unfinished)}; continue with: opeb train "
                      f"--resume {run}")  # fmt: skip
        raise TrainingInterrupted(stop.code)
    if failures:
        raise TrainingFailed(
            f"seed(s) {_listing(list(failures))} of {run} failed (see {run / LOGS}); continue "
            f"with: opeb train --resume {run}"
        )
    if stop.count:
        raise TrainingInterrupted(stop.code)


def _listing(seeds: list[int]) -> str:
    return ", ".join(str(seed) for seed in seeds)


def _say(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True)
