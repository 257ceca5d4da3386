"""The torch posterior fit against the JAX one: the same protocol gives the same nats.

The two fits share everything random (the split, the initial weights, every minibatch and the
step sizes: NumPy, from the seed, in :mod:`opeb_cli.posterior_fit`), so they take the same steps
up to float32 rounding, and after a full fit agree within the estimate's standard error.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jax")
pytest.importorskip("torch")

from test_evaluation import FOUR_ROOMS, HandMadeSkillset  # noqa: E402

from opeb_cli import evaluation, posterior_fit  # noqa: E402


def test_torch_and_jax_fits_agree_within_the_standard_error() -> None:
    # Offsets spread over 0.05 x 0.05 against step noise 0.003: a broad, quickly fitted posterior.
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.05), 5_000, seed=0)
    results = {
        backend: evaluation.score_samples(
            samples.z, samples.s_n, samples.l, 2, seed=0, steps=1000, backend=backend
        )
        for backend in ("jax", "torch")
    }
    jax_result, torch_result = results["jax"], results["torch"]
    assert 1.0 < jax_result.nats < 1.8
    assert abs(torch_result.nats - jax_result.nats) < jax_result.stderr
    np.testing.assert_array_equal(torch_result.test_index, jax_result.test_index)


KEYPOINTS = posterior_fit.DEFAULT_IMAGES.replace(
    encoder="keypoints", encoder_channels=(16, 16, 16), encoder_kernels=(3, 1, 1)
)


@pytest.mark.parametrize("fit", ["default", "legacy", KEYPOINTS], ids=["default", "legacy", "kp"])
@pytest.mark.parametrize("image_shape", [None, (13, 13, 3)])
def test_both_backends_take_the_same_steps(image_shape, fit) -> None:
    rng = np.random.default_rng(5)
    n = 400
    z = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
    if image_shape is None:
        s_n = (0.3 * z + 0.01 * rng.normal(size=(n, 2))).astype(np.float32)
    else:
        s_n = rng.uniform(0, 1, (n, 13 * 13 * 3)).astype(np.float32)
    results = [
        evaluation.score_samples(
            z, s_n, 1.0, 2, seed=4, steps=30, eval_every=10, image_shape=image_shape,
            backend=backend, fit=fit,
        )
        for backend in ("jax", "torch")
    ]
    jax_result, torch_result = results
    assert torch_result.best_step == jax_result.best_step
    # Adam divides by the root of tiny second moments, so rounding grows to ~0.1% in 30 steps.
    np.testing.assert_allclose(torch_result.test_log_q, jax_result.test_log_q, rtol=5e-3, atol=5e-3)


@pytest.mark.parametrize("fit", ["default", "legacy"])
def test_step_sizes_decay_from_the_learning_rate_to_zero(fit: str) -> None:
    settings = posterior_fit.get_fit(fit)
    rates = posterior_fit.learning_rates(4000, settings)
    assert rates[0] == pytest.approx(settings.learning_rate)
    assert np.all(np.diff(rates) <= 0)
    assert rates[-1] < 1e-3 * settings.learning_rate
    assert rates[2000] == pytest.approx(0.5 * settings.learning_rate, rel=1e-3)


def test_torch_fit_is_deterministic_for_a_seed_and_keeps_its_best_step() -> None:
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.64), 600, seed=2)
    first, again = (
        evaluation.score_samples(
            samples.z, samples.s_n, samples.l, 2, seed=2, steps=150, eval_every=50,
            backend="torch",
        )
        for _ in range(2)
    )
    assert first.summary() == again.summary()
    assert first.best_step in (50, 100, 150)


def test_torch_fit_reads_images_through_the_encoder() -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(-0.5, 0.5, (200, 2)).astype(np.float32)
    images = rng.uniform(0, 1, (200, 13 * 13 * 3)).astype(np.float32)
    result = evaluation.score_samples(
        z, images, 1.0, 2, seed=0, steps=20, eval_every=10, image_shape=(13, 13, 3),
        backend="torch",
    )
    assert np.isfinite(result.nats) and result.test_log_q.shape == (40,)
    assert FOUR_ROOMS.image_shape is None


def test_the_keypoint_encoders_3x3_layer_is_torchs_conv2d() -> None:
    import torch

    from backends import core

    rng = np.random.default_rng(1)
    kernel = rng.normal(size=(3, 3, 3, 4)).astype(np.float32)
    bias = rng.normal(size=4).astype(np.float32)
    images = rng.random((2, 5 * 6 * 3), dtype=np.float32)
    ours = core.keypoint_encoder_apply([(kernel, bias)], images, (5, 6, 3))
    nchw = torch.from_numpy(images.reshape(2, 5, 6, 3)).permute(0, 3, 1, 2)
    maps = torch.nn.functional.conv2d(
        nchw, torch.from_numpy(kernel).permute(3, 2, 0, 1), torch.from_numpy(bias), padding=1
    )
    flat = maps.permute(0, 2, 3, 1).reshape(2, 30, 4).numpy()
    expected = core.keypoint_features(flat, 5, 6)
    assert ours.shape == (2, 12)
    np.testing.assert_allclose(ours, expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ours[:, 8:], flat.max(axis=1), rtol=1e-5)  # the peaks
