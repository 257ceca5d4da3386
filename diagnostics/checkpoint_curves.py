"""Nats of evaluated checkpoints against skills executed and against training time, as a figure.

``opeb viz curves`` draws the quick checks logged during training (10,000 skills, read up to a
nat and a half low on runs whose held-out skills have a tail of low ``log q``). This draws what
``opeb eval CKPT --json`` reported for each checkpoint instead: one line per run folder, one
colour per group, and an optional dashed target (a paper's figure). Each input is the JSON that
``opeb eval --json`` printed, saved to a file; nothing in it runs.

    opeb eval RUN/checkpoints/update-000100.ckpt --json > RUN.update-000100.eval.json
    python diagnostics/checkpoint_curves.py --out FIG.png --target 7.6 \
        "per-parameter=runs/pp-*.eval.json" "pathwise=runs/pw-*.eval.json"

The time axis is each checkpoint's ``train_seconds`` on the machine that trained it, so it is
only comparable between runs trained under the same load.
"""

from __future__ import annotations

import argparse
import glob
import json
from collections import defaultdict
from pathlib import Path
from typing import Any


def read_points(pattern: str) -> dict[str, list[tuple[int, float, float]]]:
    """``(skills executed, train seconds, nats)`` of every eval JSON matching ``pattern``, sorted,
    keyed by the run folder of the checkpoint each one scored."""
    runs: dict[str, list[tuple[int, float, float]]] = defaultdict(list)
    for name in sorted(glob.glob(pattern)):
        report: dict[str, Any] = json.loads(Path(name).read_text(encoding="utf-8"))
        checkpoint = Path(report["checkpoint"])
        run = checkpoint.parent
        if run.name == "checkpoints":
            run = run.parent
        skills, seconds = int(report["skills_executed"]), float(report["train_seconds"])
        runs[str(run)].append((skills, seconds, float(report["nats"])))
    return {run: sorted(set(points)) for run, points in runs.items()}


def parse_group(text: str) -> tuple[str, str]:
    """``LABEL=GLOB`` as ``(label, glob)``."""
    label, sep, pattern = text.partition("=")
    if not sep or not label or not pattern:
        raise argparse.ArgumentTypeError(f"expected LABEL=GLOB, got {text!r}")
    return label, pattern


def draw(groups: list[tuple[str, dict[str, list[tuple[int, float, float]]]]], target: float | None):
    """The two-panel figure (a matplotlib ``Figure`` on an Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11, 4.2))
    FigureCanvasAgg(figure)
    by_skills, by_time = figure.subplots(1, 2, sharey=True)
    for index, (label, runs) in enumerate(groups):
        colour = f"C{index}"
        for number, points in enumerate(runs.values()):
            skills, seconds, nats = zip(*points)
            shown = label if number == 0 else None
            by_skills.plot(skills, nats, "o-", color=colour, lw=1.2, ms=3, label=shown)
            by_time.plot([s / 60 for s in seconds], nats, "o-", color=colour, lw=1.2, ms=3)
    for axes in (by_skills, by_time):
        if target is not None:
            axes.axhline(target, color="k", ls="--", lw=1)
        axes.grid(alpha=0.3)
    by_skills.set_xlabel("skills executed")
    by_skills.set_ylabel("nats (opeb eval of each checkpoint)")
    by_time.set_xlabel("training minutes on the machine that trained it")
    by_skills.legend(fontsize=8, loc="lower right")
    figure.tight_layout()
    return figure


def main(argv: list[str] | None = None) -> int:
    """Read the groups, draw them, write the PNG; print each run's points."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("groups", nargs="+", type=parse_group, help="LABEL=GLOB of eval JSON files")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--target", type=float, default=None, help="a dashed line at these nats")
    args = parser.parse_args(argv)
    groups = []
    for label, pattern in args.groups:
        runs = read_points(pattern)
        if not runs:
            parser.error(f"no eval JSON matches {pattern!r}")
        groups.append((label, runs))
        for run, points in runs.items():
            shown = ", ".join(f"{skills}: {nats:.3f}" for skills, _, nats in points)
            print(f"{label}  {run}  {shown}")
    draw(groups, args.target).savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
