"""Statistics over training seeds: mean, standard deviation, worst seed, IQM, bootstrap CIs.

The definitions follow rliable (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice"), reimplemented here in NumPy because the upstream package is archived:

- **scores** are given per task: a list of 1-D arrays, one per task (environment), each holding
  one score per training seed. A single multi-seed run is one task.
- **mean**: the mean over tasks of each task's mean over seeds (rliable's ``aggregate_mean``);
  for one task, the plain mean over seeds.
- **std**: the *sample* standard deviation over seeds (``ddof=1``), of one task's seeds; ``None``
  with fewer than two seeds. (Only defined for one task: a spread across tasks mixes scales.)
- **worst**: the lowest score of any seed.
- **IQM**: the interquartile mean of all scores pooled, the 25% trimmed mean exactly as
  ``scipy.stats.trim_mean(scores, 0.25)`` that rliable calls: sort the ``n`` scores, drop
  ``floor(0.25 n)`` from each end, average the rest (so 10 seeds average the middle 6, 5 seeds
  the middle 3, 3 seeds all 3; the cut is never fractional, it errs towards trimming less).
- **95% CI**: the percentile interval of a stratified bootstrap: each replicate resamples the
  seeds of every task with replacement, separately per task (each task keeps its seed count), and
  recomputes the statistic; the interval is the 2.5th and 97.5th percentile of the replicates.
  The generator is seeded (default seed 0), so the same scores always give the same interval.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

TRIM = 0.25
CONFIDENCE = 0.95
REPS = 10_000
STD_DDOF = 1

Scores = Sequence[Sequence[float]] | Sequence[np.ndarray]


def _tasks(scores: Scores) -> list[np.ndarray]:
    tasks = [np.asarray(task, dtype=float).reshape(-1) for task in scores]
    if not tasks or any(task.size == 0 for task in tasks):
        raise ValueError("every task needs at least one score")
    if not all(np.isfinite(task).all() for task in tasks):
        raise ValueError("scores must be finite")
    return tasks


def mean(scores: Scores) -> float:
    """The mean over tasks of each task's mean over seeds."""
    return float(np.mean([task.mean() for task in _tasks(scores)]))


def std(values: Sequence[float] | np.ndarray) -> float | None:
    """The sample standard deviation (``ddof=1``) of one task's seeds; ``None`` below 2 seeds."""
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.size < 2:
        return None
    return float(array.std(ddof=STD_DDOF))


def worst(scores: Scores) -> float:
    """The lowest score of any seed of any task."""
    return float(min(task.min() for task in _tasks(scores)))


def iqm(scores: Scores) -> float:
    """The interquartile mean of all scores pooled (25% trimmed mean, integer cut)."""
    pooled = np.sort(np.concatenate(_tasks(scores)))
    cut = int(TRIM * pooled.size)
    return float(pooled[cut : pooled.size - cut].mean())


def _iqm_rows(pooled: np.ndarray) -> np.ndarray:
    """The IQM of each row of ``pooled`` (replicates x scores)."""
    ordered = np.sort(pooled, axis=1)
    cut = int(TRIM * ordered.shape[1])
    return ordered[:, cut : ordered.shape[1] - cut].mean(axis=1)


def _mean_rows(tasks: list[np.ndarray]) -> np.ndarray:
    return np.mean([task.mean(axis=1) for task in tasks], axis=0)


STATISTICS: dict[str, Callable[[list[np.ndarray]], np.ndarray]] = {
    "mean": _mean_rows,
    "iqm": lambda tasks: _iqm_rows(np.concatenate(tasks, axis=1)),
}


def bootstrap_ci(
    scores: Scores,
    statistic: str = "mean",
    *,
    confidence: float = CONFIDENCE,
    reps: int = REPS,
    seed: int = 0,
) -> tuple[float, float]:
    """The percentile interval of ``statistic`` ("mean" or "iqm") under a stratified bootstrap.

    Each of ``reps`` replicates draws, for every task separately, as many seeds as the task has,
    with replacement. Deterministic for a given ``seed``.
    """
    if statistic not in STATISTICS:
        raise ValueError(f"unknown statistic {statistic!r}; choose from {sorted(STATISTICS)}")
    if not 0 < confidence < 1 or reps < 1:
        raise ValueError("confidence must lie in (0, 1) and reps be positive")
    tasks = _tasks(scores)
    rng = np.random.default_rng(seed)
    resampled = [task[rng.integers(0, task.size, size=(reps, task.size))] for task in tasks]
    values = STATISTICS[statistic](resampled)
    tail = (1 - confidence) / 2
    low, high = np.quantile(values, [tail, 1 - tail])
    return float(low), float(high)


def summarize(
    scores: Scores, *, reps: int = REPS, seed: int = 0, confidence: float = CONFIDENCE
) -> dict[str, Any]:
    """Every statistic of ``scores`` as plain JSON values (CIs ``None`` below two seeds)."""
    tasks = _tasks(scores)
    pooled = np.concatenate(tasks)
    enough = all(task.size >= 2 for task in tasks)
    summary: dict[str, Any] = {
        "seeds": int(pooled.size),
        "tasks": len(tasks),
        "mean": mean(tasks),
        "std": std(tasks[0]) if len(tasks) == 1 else None,
        "std_ddof": STD_DDOF,
        "worst": worst(tasks),
        "iqm": iqm(tasks),
        "ci_mean": None,
        "ci_iqm": None,
        "confidence": confidence,
        "bootstrap": {"reps": reps, "seed": seed, "method": "percentile, stratified by task"},
    }
    if enough:
        summary["ci_mean"] = list(bootstrap_ci(tasks, "mean", confidence=confidence, reps=reps,
                                               seed=seed))  # fmt: skip
        summary["ci_iqm"] = list(bootstrap_ci(tasks, "iqm", confidence=confidence, reps=reps,
                                              seed=seed))  # fmt: skip
    return summary


def describe(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """``(name, value)`` rows of a :func:`summarize` result, for tables and plain text."""

    def interval(value: list[float] | None) -> str:
        return "n/a (one seed)" if value is None else f"[{value[0]:.3f}, {value[1]:.3f}]"

    spread = summary["std"]
    plus = "n/a" if spread is None or not math.isfinite(spread) else f"{spread:.3f}"
    percent = f"{summary['confidence']:.0%}"
    return [
        ("seeds", str(summary["seeds"])),
        ("mean ± sample std over seeds (nats)", f"{summary['mean']:.3f} ± {plus}"),
        ("worst seed (nats)", f"{summary['worst']:.3f}"),
        ("IQM (nats)", f"{summary['iqm']:.3f}"),
        (f"{percent} CI of the mean (bootstrap)", interval(summary["ci_mean"])),
        (f"{percent} CI of the IQM (bootstrap)", interval(summary["ci_iqm"])),
    ]
