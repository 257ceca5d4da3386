"""``opeb viz curves``: quick nats against updates and skills, a line per run or seed folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from opeb_cli import curves
from opeb_cli.app import app

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SKILLS_PER_UPDATE = 256


def write_run(folder: Path, nats_by_update: dict[int, float], extra_every: int = 10) -> Path:
    """A run folder whose metrics.jsonl has plain records and quick checks at the given updates."""
    folder.mkdir(parents=True)
    rows = []
    for update in range(extra_every, max(nats_by_update) + 1, extra_every):
        row = {"updates": update, "skills_executed": SKILLS_PER_UPDATE * update, "reward": 1.0}
        if update in nats_by_update:
            row |= {"quick_nats": nats_by_update[update], "quick_stderr": 0.01}
        rows.append(json.dumps(row))
    (folder / "metrics.jsonl").write_text("\n".join(rows) + "\n")
    return folder


@pytest.fixture
def runs(tmp_path: Path) -> tuple[Path, Path]:
    single = write_run(tmp_path / "single", {50: 3.0, 100: 4.0, 150: 4.5})
    seeds = tmp_path / "seeds"
    for seed, shift in enumerate((0.0, 1.0, 2.0)):
        write_run(seeds / f"seed-{seed}", {50: 2.0 + shift, 100: 3.0 + shift, 150: 5.0 + shift})
    (seeds / "seed-2" / "metrics.jsonl").open("a").write(
        json.dumps({"updates": 200, "skills_executed": 51200, "quick_nats": 9.0}) + "\n"
    )  # an update only one seed reached is left out of the mean
    return single, seeds


def test_the_figure_has_a_panel_per_x_axis_and_a_line_per_argument(runs) -> None:
    single, seeds = runs
    figure = curves.curves_figure([curves.curve_of(single), curves.curve_of(seeds)])
    by_update, by_skills = figure.axes
    assert by_update.get_xlabel() == "updates"
    assert by_skills.get_xlabel() == "environment interactions (skills executed)"
    assert by_skills.get_xscale() == "log"
    assert "nats" in by_update.get_ylabel() and "nats" in by_skills.get_ylabel()
    for ax, scale in ((by_update, 1), (by_skills, SKILLS_PER_UPDATE)):
        lines = ax.get_lines()
        assert [line.get_label() for line in lines] == [str(single), f"{seeds} (3 seeds)"]
        np.testing.assert_allclose(lines[0].get_xdata(), np.array([50, 100, 150]) * scale)
        np.testing.assert_allclose(lines[0].get_ydata(), [3.0, 4.0, 4.5])
        np.testing.assert_allclose(lines[1].get_ydata(), [3.0, 4.0, 6.0])  # mean over seeds
        bands = ax.collections
        assert len(bands) == 1  # one std band: the seed folder's only
        top = bands[0].get_paths()[0].vertices[:, 1].max()
        assert top == pytest.approx(6.0 + np.std([5.0, 6.0, 7.0]))
    assert "mean ± 1 std over seeds" in figure.get_suptitle()


def test_viz_curves_writes_a_png(runner, runs, tmp_path: Path) -> None:
    single, seeds = runs
    result = runner.invoke(app, ["viz", "curves", str(single), str(seeds)])
    assert result.exit_code == 0, result.output
    written = single / "curves.png"
    assert written.read_bytes().startswith(PNG_MAGIC) and written.stat().st_size > 20_000
    out = tmp_path / "figs" / "fig5.png"
    result = runner.invoke(app, ["viz", "curves", str(seeds), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_a_folder_without_quick_checks_is_one_line(runner, tmp_path: Path) -> None:
    empty = tmp_path / "run"
    empty.mkdir()
    (empty / "metrics.jsonl").write_text(json.dumps({"updates": 10, "skills_executed": 5}) + "\n")
    result = runner.invoke(app, ["viz", "curves", str(empty)])
    assert result.exit_code == 2
    assert "no quick check (quick_nats)" in result.stderr and "Traceback" not in result.output
    result = runner.invoke(app, ["viz", "curves", str(tmp_path / "nothing")])
    assert result.exit_code == 2 and "is not a run folder" in result.stderr
    assert not (empty / "curves.png").exists()
