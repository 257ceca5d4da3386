"""The posterior mixed with the uniform density on the skills' box, its weight chosen on validation.

A fitted posterior that is sure and wrong on a rare observation scores it at hundreds of nats
below zero (measured on qr-pick-place: one held-out sample at -413). The mixture ``(1 - w) q +
w U`` is a density still, so the bound stays a bound, and its log never falls below ``log w``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from opeb_cli import evaluation, posterior_fit


def _truncated_log_density(u: np.ndarray, mean: float, std: float) -> np.ndarray:
    mass = norm.cdf(0.5, mean, std) - norm.cdf(-0.5, mean, std)
    return norm.logpdf(u, mean, std) - math.log(mass)


def test_the_mixture_is_a_density_never_below_its_weight() -> None:
    grid = np.linspace(-0.5, 0.5, 200_001)
    terms = _truncated_log_density(grid, 0.1, 0.02)[:, None]
    for weight in (0.0, 1e-3, 0.01):
        mixed = posterior_fit.mix_uniform(terms, weight)
        assert np.trapezoid(np.exp(mixed[:, 0]), grid) == pytest.approx(1.0, abs=1e-6)
        if weight:
            assert mixed.min() >= math.log(weight) - 1e-12
    np.testing.assert_array_equal(posterior_fit.mix_uniform(terms, 0.0), terms)


def test_the_weight_is_chosen_on_validation() -> None:
    rng = np.random.default_rng(0)
    sure = rng.normal(2.0, 0.1, (5000, 3))  # a confident posterior, right everywhere
    assert posterior_fit.choose_uniform_weight(sure, 0.01) == 0.0
    wrong = sure.copy()
    wrong[:20, 1] = -400.0  # ... but sure and wrong on a few observations
    chosen = posterior_fit.choose_uniform_weight(wrong, 0.01)
    assert chosen in posterior_fit.uniform_candidates(0.01) and chosen > 0.0
    assert posterior_fit.uniform_candidates(0.0) == [0.0]
    assert posterior_fit.uniform_candidates(0.01) == pytest.approx([0, 1e-2, 1e-3, 1e-4, 1e-5])


def test_the_image_default_mixes_and_records_its_weight() -> None:
    assert posterior_fit.DEFAULT_IMAGES.uniform_mix == 0.01
    assert posterior_fit.DEFAULT.uniform_mix == 0.0  # flat observations: the posterior as fitted
    rng = np.random.default_rng(1)
    z = rng.uniform(-1, 1, (600, 2)).astype(np.float32)
    s_n = (z + 0.02 * rng.standard_normal((600, 2))).astype(np.float32)
    s_n[::25] = rng.uniform(-1, 1, (24, 2))  # a few observations that say nothing of their skill
    short = "default:max_steps=300,min_steps=300,eval_every=100"
    plain, mixed = (
        evaluation.score_samples(z, s_n, 2.0, 2, 0, fit=f"{short},uniform_mix={w}")
        for w in (0.0, 0.01)
    )
    assert plain.uniform_weight == 0.0
    # validation sees the sure-and-wrong samples: the largest weight (measured: 2.23 nats
    # against 2.06 without, the worst held-out log q -6.4 against -14.6)
    assert mixed.uniform_weight == 0.01
    assert mixed.summary()["uniform_weight"] == 0.01 and mixed.fit["uniform_mix"] == 0.01
    assert mixed.nats > plain.nats + 0.1
    # the same fit underneath: no held-out sample reads below log w per coordinate, and the
    # mixture moves each sample by at most -2 log(1 - w)
    assert mixed.test_log_q.min() >= 2 * math.log(0.01) - mixed.h_z - 1e-9
    assert np.all(mixed.test_log_q >= plain.test_log_q + 2 * math.log1p(-0.01) - 1e-9)


@pytest.mark.parametrize("bad", ["-0.1", "0.6", "nan", "some"])
def test_a_bad_weight_is_refused(bad: str) -> None:
    with pytest.raises(posterior_fit.UnknownFitError):
        posterior_fit.get_fit(f"default:uniform_mix={bad}")
