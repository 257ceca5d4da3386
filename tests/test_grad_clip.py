"""``policy.max_grad_norm``: theta's gradient (or its estimate) held to a norm before each step.

The rule itself (:func:`backends.core.clip_to_norm`), and that an SGD step of the per-parameter
estimator then moves theta by exactly ``lr x max_grad_norm`` when its estimate is longer, and by
``lr x`` the estimate's norm when it is not. The two backends' agreement with it is pinned in
``tests/test_parity.py`` (pathwise and per-parameter) and ``tests/test_paper_torch.py`` (paper).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_parity import PER_PARAMETER, with_section  # noqa: E402

from backends import core  # noqa: E402
from backends.jax import learner as jax_learner  # noqa: E402
from backends.torch import learner as torch_learner  # noqa: E402
from opeb_cli.config import Config  # noqa: E402


def test_a_longer_gradient_is_scaled_to_the_norm_and_a_shorter_one_is_not() -> None:
    grads = [np.array([3.0, 0.0]), np.array([[0.0], [4.0]])]  # joint norm 5
    clipped = core.clip_to_norm(grads, 2.0)
    np.testing.assert_allclose(clipped[0], [1.2, 0.0])
    np.testing.assert_allclose(clipped[1], [[0.0], [1.6]])
    assert np.sqrt(sum(np.sum(g * g) for g in clipped)) == pytest.approx(2.0)
    for max_norm in (5.0, 10.0, 0.0):  # at or above the norm, and 0 (off): unchanged
        kept = core.clip_to_norm(grads, max_norm)
        for before, after in zip(grads, kept):
            np.testing.assert_allclose(after, before)


def test_a_zero_gradient_stays_zero() -> None:
    (kept,) = core.clip_to_norm([np.zeros(3)], 1.0)
    assert np.all(np.isfinite(kept)) and not np.any(kept)


def test_a_negative_norm_is_refused() -> None:
    raw = PER_PARAMETER.model_dump()
    raw["policy"]["max_grad_norm"] = -1.0
    with pytest.raises(ValueError, match="max_grad_norm"):
        Config.model_validate(raw)


def sgd_step_length(config: Config, backend: str) -> tuple[float, float]:
    """One per-parameter update with SGD on theta: how far theta moved, and the estimate's norm."""
    if backend == "jax":
        learner = jax_learner.Learner(config)
        before = np.asarray(learner.state["theta"])
        state, metrics = learner.update(learner.state, jax.random.PRNGKey(21))
        after = np.asarray(state["theta"])
    else:
        learner = torch_learner.Learner(config)
        before = learner.state.theta.detach().numpy().copy()
        metrics = learner.step()
        after = learner.state.theta.detach().numpy()
    return float(np.linalg.norm(after - before)), float(metrics["grad_norm_theta"])


@pytest.mark.parametrize("backend", ["jax", "torch"])
@pytest.mark.parametrize("max_norm", [0.0, 0.005])
def test_an_sgd_step_is_bounded_by_lr_times_the_norm(
    max_norm: float, backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")
    config = with_section(PER_PARAMETER, "policy", max_grad_norm=max_norm)
    moved, estimate = sgd_step_length(config, backend)
    lr = config.policy.lr  # the schedule's first step
    # the estimate is longer than the norm tried (measured: 0.018 in JAX, 0.009 in torch, whose
    # learner draws its own replay first)
    assert estimate > 1.5 * 0.005
    expected = lr * (max_norm if max_norm else estimate)
    assert moved == pytest.approx(expected, rel=5e-3)  # float32 differences of theta
