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
    # Offsets spread over half of each room against step noise 0.003, 3,000 steps: on this
    # machine the two backends read 5.797 / 5.803, 5.792 / 5.799 and 5.783 / 5.796 at fit seeds
    # 0 / 1 / 2 (standard error 0.03). A spread of 0.05 of a room, where the offset that tells
    # the skills apart is a small ripple on the room centres, is no test of agreement: there
    # fits of either backend land anywhere from 0 to 1.7 nats with the seed (docs/evaluation.md).
    samples = evaluation.collect_samples(HandMadeSkillset(side=1.0, spread=0.5), 5_000, seed=0)
    results = {
        backend: evaluation.score_samples(
            samples.z, samples.s_n, samples.l, 2, seed=0, steps=3000, backend=backend
        )
        for backend in ("jax", "torch")
    }
    jax_result, torch_result = results["jax"], results["torch"]
    assert 5.5 < jax_result.nats < 6.1
    assert abs(torch_result.nats - jax_result.nats) < jax_result.stderr
    np.testing.assert_array_equal(torch_result.test_index, jax_result.test_index)


KEYPOINTS = posterior_fit.SHORT_IMAGES.replace(
    encoder="keypoints", encoder_channels=(16, 16, 16), encoder_kernels=(3, 1, 1)
)


SILU = posterior_fit.SHORT.replace(activation="silu", ema=0.9)


@pytest.mark.parametrize(
    "fit", ["default", "legacy", "short", KEYPOINTS, SILU],
    ids=["default", "legacy", "short", "kp", "silu"],
)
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
            z, s_n, 1.0, 2, seed=4, steps=6, eval_every=3, image_shape=image_shape,
            backend=backend, fit=fit,
        )
        for backend in ("jax", "torch")
    ]
    jax_result, torch_result = results
    assert torch_result.best_step == jax_result.best_step
    # The same steps: 6 of them (for images, 6 joint then 6 of the head alone), the default's
    # switch to the truncated loss at step 3 included, agree to float32 rounding. Later, Adam's
    # division by the root of tiny second moments grows that rounding chaotically (measured on
    # these random images: 1e-4 to 2e-2 apart after 16 steps, 7e-3 to 0.12 after 30, depending
    # on the fit; with the image default's step of 6e-3, 3e-3 apart after 8), so longer fits are
    # compared by their nats (the test above), not step by step.
    np.testing.assert_allclose(
        torch_result.test_log_q, jax_result.test_log_q, rtol=1e-3, atol=1e-3
    )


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


def _trainer(backend: str, settings: posterior_fit.FitSettings, data, params):
    if backend == "jax":
        from backends.jax.posterior import JaxPosteriorTrainer as Trainer
    else:
        from backends.torch.posterior import TorchPosteriorTrainer as Trainer
    return Trainer(params, data, data, None, settings)


def _numpy(params) -> list[np.ndarray]:
    return [np.asarray(t.detach() if hasattr(t, "detach") else t, dtype=np.float64)
            for layers in params.values() for pair in layers for t in pair]


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_the_weight_average_is_what_is_validated_kept_and_scored(backend: str) -> None:
    rng = np.random.default_rng(3)
    z = rng.uniform(-0.5, 0.5, (300, 2)).astype(np.float32)
    data = ((0.3 * z + 0.01 * rng.normal(size=(300, 2))).astype(np.float32), z)
    steps = 12
    averaged = posterior_fit.SHORT.replace(ema=0.5, max_steps=steps, learning_rate=0.02)
    params = posterior_fit.initial_params(rng, 2, 2, None, averaged)
    indices = rng.integers(0, 300, (steps, 64), dtype=np.int32)
    rates = posterior_fit.learning_rates(steps, averaged)
    decays = posterior_fit.ema_decays(steps, averaged)
    assert 0.0 < decays[0] < decays[-1] == pytest.approx(0.5)  # min(ema, (1 + t) / (10 + t))
    # the plain weights, one step at a time, and their average by hand
    plain = _trainer(backend, averaged.replace(ema=0.0), data, params)
    expected = _numpy(params)
    zero = np.zeros(1, np.float32)  # no average, no truncation term
    for t in range(steps):
        plain.run(indices[t : t + 1], rates[t : t + 1], zero, zero)
        weights = _numpy(plain.snapshot())
        expected = [decays[t] * a + (1 - decays[t]) * w for a, w in zip(expected, weights)]
    trainer = _trainer(backend, averaged, data, params)
    trainer.run(indices, rates, decays, np.zeros(steps, np.float32))
    kept = trainer.snapshot()
    for ours, theirs in zip(_numpy(kept), expected):
        np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-6)
    assert max(np.abs(a - w).max() for a, w in zip(_numpy(kept), weights)) > 1e-3
    mean_log_q = float(np.mean(trainer.log_prob(kept, *data)))
    assert trainer.validation_score() == pytest.approx(mean_log_q, rel=1e-5)


def test_both_backends_average_the_same_weights() -> None:
    rng = np.random.default_rng(5)
    z = rng.uniform(-0.5, 0.5, (400, 2)).astype(np.float32)
    s_n = (0.3 * z + 0.01 * rng.normal(size=(400, 2))).astype(np.float32)
    fit = posterior_fit.DEFAULT.replace(ema=0.9, warmup=10)
    jax_result, torch_result = (
        evaluation.score_samples(
            z, s_n, 1.0, 2, seed=4, steps=30, eval_every=10, backend=backend, fit=fit
        )
        for backend in ("jax", "torch")
    )
    assert torch_result.best_step == jax_result.best_step
    assert jax_result.fit["ema"] == 0.9 and jax_result.fit["warmup"] == 10
    np.testing.assert_allclose(torch_result.test_log_q, jax_result.test_log_q, rtol=5e-3, atol=5e-3)


def test_the_warm_up_rises_linearly_then_the_cosine_decays() -> None:
    settings = posterior_fit.DEFAULT.replace(warmup=100, learning_rate=0.01)
    rates = posterior_fit.learning_rates(1100, settings)
    np.testing.assert_allclose(rates[:100], 0.01 * np.arange(1, 101) / 100, rtol=1e-6)
    assert rates[100] == pytest.approx(0.01) and np.all(np.diff(rates[100:]) <= 0)
    assert rates[600] == pytest.approx(0.005, rel=1e-3)
    unwarmed = posterior_fit.learning_rates(1000, settings.replace(warmup=0))
    np.testing.assert_array_equal(rates[100:], unwarmed)
