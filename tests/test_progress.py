"""The terminal progress display: at 80 columns the bar, M/N, rate and ETA stay visible."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from rich.console import Console

from opeb_cli.config import Config
from opeb_cli.progress import COMPILING, TrainingProgress, compact_metrics
from opeb_cli.training import RunHooks

ROW = {
    "updates": 40, "skills_executed": 10240, "reward": 1.7312, "log_q": 2.5621,
    "kl_replay": 0.77091, "kl_onpolicy_measured": 0.92261, "kl_onpolicy_predicted": 0.73402,
    "skill_side": 1.0, "quick_nats": 2.9813, "updates_per_second": 10.9, "grad_norm_theta": 3.0,
}


def rendered(progress: TrainingProgress, console: Console) -> list[str]:
    """The lines the display shows now (what the console recorded since the last call)."""
    for renderable in progress.get_renderables():
        console.print(renderable)
    return console.export_text().splitlines()


@pytest.mark.parametrize("width", [80, 100, 160])
def test_the_bar_line_keeps_count_rate_and_eta_and_metrics_go_below(width: int) -> None:
    console = Console(width=width, record=True, force_terminal=True, color_system=None,
                      file=io.StringIO())
    progress = TrainingProgress(console)
    config = Config.model_validate({"budget": {"updates": 2000}})
    hooks = RunHooks(config, Path("unused"), io.StringIO(), console, progress)
    before = rendered(progress, console)
    assert before[0].startswith(COMPILING) and "0/2000" in before[0]
    assert re.search(r"\d+:\d\d:\d\d$", before[0])  # the elapsed time, ticking while it compiles
    for _ in range(39):  # as the loop does: updates 1 to 39, then update 40's record
        hooks.should_stop()
    hooks.record(ROW)
    bar, *below = rendered(progress, console)
    assert bar.startswith("training") and "40/2000" in bar
    assert re.search(r"[\d.]+ upd/s", bar) and re.search(r"\d+:\d\d:\d\d \d+:\d\d:\d\d$", bar)
    assert len(bar) <= width and all(len(line) <= width for line in below)
    text = " ".join(below)
    for piece in ("reward 1.731", "log_q 2.562", "kl 0.7709", "kl_on 0.923/0.734", "l 1",
                  "quick 2.981"):
        assert piece in text
    assert "grad_norm_theta" not in text and "updates_per_second" not in text
    hooks.should_stop()  # the loop asks after every record: update 40 is counted once
    assert "40/2000" in rendered(progress, console)[0]


def test_compact_metrics_fits_one_80_column_line() -> None:
    line = compact_metrics({key: value for key, value in ROW.items() if key != "updates"})
    assert len(line) <= 80
    assert compact_metrics({"reward": 1.0}) == "reward 1"
