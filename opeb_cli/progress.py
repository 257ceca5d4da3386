"""The progress display of ``opeb train`` on a terminal: a bar line, and the metrics below it.

The bar line holds, in this order, what it is doing (``compiling ...`` until the first update
is done, then ``training``), the bar, ``M/N`` updates, the rate in updates per second, the
estimated time left and the time elapsed; it fits 80 columns, where the bar shrinks first. The
latest key metrics go on their own line below it, wrapped rather than pushing the bar off.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console, RenderableType
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

COMPILING = "compiling ..."
TRAINING = "training"


def compact_metrics(latest: dict[str, float]) -> str:
    """The metrics line: ``reward 1.73  log_q 2.56  kl 0.771  kl_on 0.92/0.73  l 1  quick 2.98``
    (``kl_on``: the on-policy KL measured / predicted; the rate is on the bar line already)."""
    parts = []
    for key, label in (("reward", "reward"), ("log_q", "log_q"), ("kl_replay", "kl")):
        if key in latest:
            parts.append(f"{label} {latest[key]:.4g}")
    measured, predicted = latest.get("kl_onpolicy_measured"), latest.get("kl_onpolicy_predicted")
    if measured is not None and predicted is not None:
        parts.append(f"kl_on {measured:.3g}/{predicted:.3g}")
    for key, label in (("skill_side", "l"), ("quick_nats", "quick")):
        if key in latest:
            parts.append(f"{label} {latest[key]:.4g}")
    return "  ".join(parts)


class RateColumn(ProgressColumn):
    """Updates per second over the last half minute (rich's speed estimate)."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        shown = "? upd/s" if speed is None else f"{speed:.3g} upd/s"
        return Text(shown, style="progress.data.speed")


class TrainingProgress(Progress):
    """A :class:`~rich.progress.Progress` with one more line, the metrics, under its bars."""

    def __init__(self, console: Console) -> None:
        self.metrics = Text("")
        super().__init__(
            TextColumn("{task.description}"),
            BarColumn(bar_width=None),
            MofNCompleteColumn(),
            RateColumn(),
            TimeRemainingColumn(),
            TimeElapsedColumn(),
            console=console,
            expand=True,
        )

    def show_metrics(self, line: str) -> None:
        """Replace the metrics line."""
        self.metrics = Text(line, overflow="fold")
        self.refresh()

    def get_renderables(self) -> Any:
        table: RenderableType = self.make_tasks_table(self.tasks)
        yield table
        if self.metrics.plain:
            yield self.metrics
