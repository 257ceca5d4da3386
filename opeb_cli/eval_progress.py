"""How ``opeb eval`` shows its progress: bars on a terminal, otherwise one line per phase.

Both follow :class:`opeb_cli.evaluation.Progress`: the phases ``rollout`` (skills executed),
``maps`` (images read as blend maps, when the fit reads them: :mod:`opeb_cli.blend_maps`),
``fit`` (steps of the most the fit takes; it ends with a call whose ``done`` equals ``total``,
also when the fit stopped early) and ``score`` (held-out samples). Everything goes to stderr, so
``opeb eval --json`` still prints one JSON object on stdout.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as RichProgress

PHASES = {
    "rollout": "rolling out skills",
    "maps": "reading blend maps",
    "fit": "fitting the posterior",
    "score": "scoring held-out samples",
}
# what a phase's count counts, in its line when it ends
UNITS = {
    "rollout": "skills executed",
    "maps": "images",
    "fit": "steps",
    "score": "held-out samples",
}


class LineProgress:
    """One line per phase, when it ends: what it did and how long it took."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self._started: dict[str, float] = {}

    def __call__(self, phase: str, done: int, total: int, detail: str = "") -> None:
        now = time.perf_counter()
        started = self._started.setdefault(phase, now)
        if done < total:
            return
        extra = f", {detail}" if detail else ""
        self._stream.write(
            f"{phase}: {done:,} {UNITS.get(phase, 'done')}{extra} ({now - started:.1f} s)\n"
        )
        self._stream.flush()


class BarProgress:
    """A rich progress bar per phase."""

    def __init__(self, bars: RichProgress) -> None:
        self._bars = bars
        self._tasks: dict[str, int] = {}

    def __call__(self, phase: str, done: int, total: int, detail: str = "") -> None:
        if phase not in self._tasks:
            self._tasks[phase] = self._bars.add_task(
                PHASES.get(phase, phase), total=total, detail=detail
            )
        self._bars.update(self._tasks[phase], completed=done, total=total, detail=detail)


@contextmanager
def reporter(console: Console) -> Iterator[LineProgress | BarProgress]:
    """The progress of one evaluation on ``console`` (stderr): bars if it is a terminal."""
    if not console.is_terminal:
        yield LineProgress(console.file)
        return
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[detail]}"),
    )
    with RichProgress(*columns, console=console, transient=False) as bars:
        yield BarProgress(bars)
