"""``opeb viz curves``: the paper's Figure 5, quick nats over training, from ``metrics.jsonl``.

Two panels: ``quick_nats`` against updates, and against skills executed (the environment
interactions, log scale). Each argument is one line: a run folder, or a folder of seeds (its
``seed-N/`` run folders, as ``opeb train --seeds`` and ``opeb report`` write them), drawn as the
mean over the seeds with a band of one standard deviation, at the updates every seed recorded.
Only the records that hold a quick check are read (``logging.quick_eval_every``). matplotlib is
imported inside the functions and draws with its Agg canvas, without pyplot's global state.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from opeb_cli.metrics_log import METRICS, read_records
from opeb_cli.training import RunDirError

SEED_FOLDER = re.compile(r"seed-(\d+)$")


@dataclass
class Curve:
    """One line of the figure: quick nats (mean over ``seeds`` runs, and their std) by update."""

    label: str
    updates: np.ndarray
    skills: np.ndarray
    nats: np.ndarray
    std: np.ndarray | None
    seeds: int


def read_points(run_dir: Path) -> dict[int, tuple[float, float]]:
    """``{updates: (skills executed, quick nats)}`` of every record of a run with a quick check
    (a later record of the same update wins; unreadable lines are skipped)."""
    points: dict[int, tuple[float, float]] = {}
    for row in read_records(run_dir / METRICS):
        updates, skills = row.get("updates"), row.get("skills_executed")
        nats = row.get("quick_nats")
        if all(_is_number(value) for value in (updates, skills, nats)):
            points[int(updates)] = (float(skills), float(nats))
    return points


def seed_folders(folder: Path) -> list[Path]:
    """The ``seed-N`` run folders directly under ``folder``, by seed."""
    found = [path for path in folder.iterdir() if path.is_dir() and SEED_FOLDER.match(path.name)]
    found = [path for path in found if (path / METRICS).is_file()]
    return sorted(found, key=lambda path: int(SEED_FOLDER.match(path.name).group(1)))


def curve_of(folder: Path) -> Curve:
    """The line of a run folder or of a folder of seeds; :class:`RunDirError` if it has none."""
    if not folder.is_dir():
        raise RunDirError(f"{str(folder)!r} is not a run folder")
    seeds = [] if (folder / METRICS).is_file() else seed_folders(folder)
    runs = [read_points(path) for path in seeds] if seeds else [read_points(folder)]
    if not seeds and not (folder / METRICS).is_file():
        raise RunDirError(f"{str(folder)!r} holds no {METRICS} and no seed-N/ run folders")
    common = sorted(set.intersection(*(set(run) for run in runs)))
    if not common:
        raise RunDirError(
            f"{str(folder)!r}: no quick check (quick_nats) in {METRICS}"
            + (" at an update every seed recorded" if len(runs) > 1 else "")
            + "; see logging.quick_eval_every"
        )
    skills = np.asarray([[run[update][0] for update in common] for run in runs])
    nats = np.asarray([[run[update][1] for update in common] for run in runs])
    label = str(folder)
    if seeds:
        label += f" ({len(seeds)} seeds)"
    return Curve(
        label=label,
        updates=np.asarray(common),
        skills=skills.mean(axis=0),
        nats=nats.mean(axis=0),
        std=nats.std(axis=0) if seeds else None,
        seeds=len(runs) if seeds else 1,
    )


def curves_figure(curves: list[Curve]) -> Any:
    """The two-panel figure of ``curves`` (a matplotlib ``Figure`` on an Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12, 4.6), layout="constrained")
    FigureCanvasAgg(figure)
    by_update, by_skills = figure.subplots(1, 2)
    for index, curve in enumerate(curves):
        colour = f"C{index % 10}"
        for ax, x in ((by_update, curve.updates), (by_skills, curve.skills)):
            ax.plot(x, curve.nats, color=colour, marker=".", label=curve.label)
            if curve.std is not None:
                ax.fill_between(
                    x, curve.nats - curve.std, curve.nats + curve.std, color=colour, alpha=0.2,
                    lw=0,
                )
    by_update.set_xlabel("updates")
    by_update.set_title("quick nats against updates")
    by_skills.set_xscale("log")
    by_skills.set_xlabel("environment interactions (skills executed)")
    by_skills.set_title("quick nats against interactions")
    for ax in (by_update, by_skills):
        ax.set_ylabel("quick I^V(Z; S_n) (nats)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=9)
    several = any(curve.std is not None for curve in curves)
    figure.suptitle(
        "quick nats during training" + (" (mean ± 1 std over seeds)" if several else "")
    )
    return figure


def draw_curves(folders: list[Path], out_path: Path) -> Path:
    """Draw the curves of ``folders`` into the PNG ``out_path``; return the path."""
    figure = curves_figure([curve_of(folder) for folder in folders])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_path, dpi=110)
    return out_path


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
