"""How a finite-difference run's gradient estimate held up, from its ``metrics.jsonl``.

For the ``per-parameter`` and ``paper`` estimators, each logged update carries the estimate's
cosine with the autodiff gradient of the same reward, the critics' median slope
signal-to-noise and the policy's KL from its replay (``docs/metrics.md``). Per run this prints
the mean cosine over updates 1-100, 101-200 and 201 on; the median slope signal-to-noise over
updates 1-100 and over the run; the least and largest KL from replay over the last 50 updates
(where the off-policy reward stops telling the truth, ``docs/results.md``); and the last skill
side. A run folder's metrics are plain JSON lines; nothing in them runs.

    python diagnostics/estimate_health.py RUN [RUN2 ...]
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opeb_cli.metrics_log import read_records  # noqa: E402

RANGES = ((1, 100), (101, 200), (201, None))  # the update ranges of the mean cosine
COSINE_KEYS = ("gradient_cosine_vs_pathwise", "gradient_cosine_vs_copies")
LAST = 50  # the last updates whose KL from replay is reported


def values(rows: list[dict[str, Any]], key: str, first: int, last: int | None) -> list[float]:
    """``key`` of the rows whose update lies in ``[first, last]`` (``last`` None: to the end)."""
    return [
        float(row[key]) for row in rows
        if key in row and row["updates"] >= first and (last is None or row["updates"] <= last)
    ]


def health(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The summary that :func:`main` prints, as numbers (None where a run logged nothing)."""
    key = next((k for k in COSINE_KEYS if any(k in row for row in rows)), COSINE_KEYS[0])
    cosines = []
    for first, last in RANGES:
        found = values(rows, key, first, last)
        cosines.append(statistics.mean(found) if found else None)
    snr_early = values(rows, "critic_slope_snr_median", 1, 100)
    snr_all = values(rows, "critic_slope_snr_median", 1, None)
    end = rows[-1]["updates"] if rows else 0
    kl = values(rows, "kl_replay", end - LAST, None)
    return {
        "updates": end,
        "cosine": cosines,
        "snr": [
            statistics.median(snr_early) if snr_early else None,
            statistics.median(snr_all) if snr_all else None,
        ],
        "kl_replay_last": [min(kl), max(kl)] if kl else None,
        "skill_side": rows[-1].get("skill_side") if rows else None,
    }


def _text(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def main(argv: list[str] | None = None) -> None:
    runs = [Path(arg) for arg in (sys.argv[1:] if argv is None else argv)]
    if not runs:
        sys.exit("usage: python diagnostics/estimate_health.py RUN [RUN2 ...]")
    for run in runs:
        summary = health(read_records(run))
        cosine = " / ".join(_text(c) for c in summary["cosine"])
        snr = " / ".join(_text(s) for s in summary["snr"])
        kl = summary["kl_replay_last"]
        kl_text = "-" if kl is None else f"{kl[0]:.2f} to {kl[1]:.2f}"
        print(
            f"{run}: {summary['updates']} updates; cosine 1-100 / 101-200 / 201- {cosine}; "
            f"slope SNR 1-100 / run {snr}; KL from replay, last {LAST} updates {kl_text}; "
            f"skill side {_text(summary['skill_side'])}"
        )


if __name__ == "__main__":
    main()
