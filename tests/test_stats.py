"""The multi-seed statistics: known values by hand, the bootstrap's determinism and coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from opeb_cli import stats


def test_mean_std_and_worst_by_hand() -> None:
    values = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]
    assert stats.mean([values]) == pytest.approx(5.0)
    # sum of squared deviations 32, over n - 1 = 7
    assert stats.std(values) == pytest.approx(math.sqrt(32 / 7))
    assert stats.worst([values]) == 2.0
    assert stats.std([3.0]) is None


def test_mean_over_tasks_is_the_mean_of_task_means() -> None:
    # rliable's aggregate mean: each task weighs the same whatever its seed count
    assert stats.mean([[1.0, 3.0], [10.0, 20.0, 30.0]]) == pytest.approx((2.0 + 20.0) / 2)
    assert stats.worst([[1.0, 3.0], [0.5, 20.0]]) == 0.5


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        # 10 seeds: floor(2.5) = 2 dropped at each end, the middle 6 averaged
        (list(range(10)), (2 + 3 + 4 + 5 + 6 + 7) / 6),
        # 5 seeds: floor(1.25) = 1 dropped at each end
        ([9.0, 1.0, 5.0, 3.0, 100.0], (3.0 + 5.0 + 9.0) / 3),
        # 4 seeds: 1 dropped at each end
        ([1.0, 2.0, 3.0, 10.0], 2.5),
        # 3 seeds: floor(0.75) = 0, nothing dropped
        ([1.0, 2.0, 6.0], 3.0),
        # 8 seeds: 2 dropped at each end
        ([8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, -50.0], (3.0 + 4.0 + 5.0 + 6.0) / 4),
    ],
)
def test_iqm_drops_the_integer_quarter_at_each_end(values: list[float], expected: float) -> None:
    assert stats.iqm([values]) == pytest.approx(expected)


def test_iqm_pools_the_tasks() -> None:
    assert stats.iqm([[0.0, 1.0], [2.0, 3.0]]) == pytest.approx(1.5)  # middle two of 0..3


def test_bootstrap_is_deterministic_and_brackets_the_estimate() -> None:
    values = np.random.default_rng(1).normal(6.0, 0.5, 10)
    first = stats.bootstrap_ci([values], "mean", reps=2000, seed=3)
    assert first == stats.bootstrap_ci([values], "mean", reps=2000, seed=3)
    assert first != stats.bootstrap_ci([values], "mean", reps=2000, seed=4)
    assert first[0] < values.mean() < first[1]
    low, high = stats.bootstrap_ci([values], "iqm", reps=2000)
    assert low < stats.iqm([values]) < high


def test_bootstrap_keeps_each_tasks_seeds_apart() -> None:
    # Every seed of task A scores 0 and of task B 100: a stratified resample always holds both
    # tasks' seeds, so the mean over tasks is 50 in every replicate (a pooled resample is not).
    interval = stats.bootstrap_ci([[0.0] * 4, [100.0] * 4], "mean", reps=500)
    assert interval == pytest.approx((50.0, 50.0))
    assert stats.bootstrap_ci([[0.0] * 3, [100.0] * 5], "iqm", reps=500) == pytest.approx(
        (stats.iqm([[0.0] * 3, [100.0] * 5]),) * 2
    )


@pytest.mark.parametrize("statistic", ["mean", "iqm"])
def test_bootstrap_ci_covers_the_true_mean_at_about_its_nominal_rate(statistic: str) -> None:
    # 10 seeds from N(6, 1): the mean and (the distribution being symmetric) the IQM of the
    # population are 6. A percentile interval from 10 draws covers a little under 95%.
    rng = np.random.default_rng(2026)
    repetitions = 300
    covered = 0
    for repetition in range(repetitions):
        values = rng.normal(6.0, 1.0, 10)
        low, high = stats.bootstrap_ci([values], statistic, reps=1000, seed=repetition)
        covered += low <= 6.0 <= high
    assert 0.85 <= covered / repetitions <= 0.99, covered


def test_summarize_gives_every_statistic_and_none_for_one_seed() -> None:
    summary = stats.summarize([[5.0, 6.0, 7.0]], reps=500)
    assert (summary["seeds"], summary["mean"], summary["worst"]) == (3, 6.0, 5.0)
    assert summary["std"] == pytest.approx(1.0) and summary["std_ddof"] == 1
    assert summary["ci_mean"][0] < 6.0 < summary["ci_mean"][1]
    single = stats.summarize([[5.0]])
    assert single["std"] is None and single["ci_mean"] is None and single["iqm"] == 5.0
    assert ("mean ± sample std over seeds (nats)", "5.000 ± n/a") in stats.describe(single)


def test_bad_scores_are_refused() -> None:
    for bad in ([], [[]], [[1.0, float("nan")]]):
        with pytest.raises(ValueError):
            stats.summarize(bad)
    with pytest.raises(ValueError):
        stats.bootstrap_ci([[1.0, 2.0]], "median")
