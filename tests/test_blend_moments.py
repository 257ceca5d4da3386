"""The blend maps' moments: each lit map's mass and centroid, read by the image posterior's head.

On the QR tasks' images the white map is the agent's bilinear weights, so its centroid is the
agent's position and its mass one pixel's worth; :func:`opeb_cli.blend_maps.map_moments`
computes both, the evaluation standardises them (the masses with a floored std) and the
posterior's head reads them beside the encoders' features, under either backend.
"""

from __future__ import annotations

import numpy as np
import pytest

from backends import core
from environments import qr_code
from opeb_cli import blend_maps, evaluation, posterior_fit
from tests.test_blend_maps import qr_backgrounds

SHAPE = (13, 13, 3)


def _agent_images(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    position = np.random.default_rng(seed).uniform(-1, 1, (n, 2)).astype(np.float32)
    return position, qr_code.flatten(qr_code.draw_agent(qr_backgrounds(n, seed + 1), position))


def test_the_white_maps_centroid_is_the_agents_position_and_its_mass_one_pixel() -> None:
    position, flat = _agent_images(64, 3)
    joined, shape, colours = blend_maps.with_blend_maps(flat, SHAPE, 2)
    assert colours == [[1.0, 1.0, 1.0]]
    moments = blend_maps.map_moments(joined, shape, 1)
    assert moments.shape == (64, 3)
    np.testing.assert_allclose(moments[:, 0] * 169, 1.0, atol=1e-4)  # the weights sum to 1
    np.testing.assert_allclose(moments[:, 1:], position, atol=1e-3)  # column (x), then row (y)


def test_a_dark_map_has_no_mass_and_its_centroid_at_the_origin() -> None:
    joined = np.zeros((2, 4 * 5 * 4), np.float32)
    joined.reshape(2, 20, 4)[1, 19, 3] = 0.5  # the last pixel: bottom right
    moments = blend_maps.map_moments(joined, (4, 5, 4), 1)
    np.testing.assert_array_equal(moments[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(moments[1], [0.5 / 20, 1.0, 1.0], atol=1e-6)


def test_the_masses_std_is_floored_and_the_maps_are_read_as_they_are() -> None:
    rng = np.random.default_rng(0)
    pixels = 2 * 2 * 4
    x = rng.uniform(0, 1, (1000, pixels + 3)).astype(np.float32)
    x[:, pixels] = 1 / 4  # the mass: one pixel's worth on every image ...
    x[0, pixels] = 1 / 4 + 1e-4  # ... but one, where a blend misread a pixel
    mean, std = evaluation.input_standardisation(x, (2, 2, 4), 1)
    assert std[pixels] == pytest.approx(0.1 / 4, rel=1e-3)
    assert abs((x[0, pixels] - mean[pixels]) / std[pixels]) < 0.01  # not hundreds of stds
    mapped = np.arange(pixels) % 4 == 3
    np.testing.assert_array_equal(mean[:pixels][mapped], 0.0)
    np.testing.assert_array_equal(std[:pixels][mapped], 1.0)
    # the pixels' own channels and the centroids: standardised as usual
    plain_mean, plain_std = evaluation.standardisation(x)
    ordinary = np.r_[~mapped, [False], [True, True]]
    np.testing.assert_allclose(mean[ordinary], plain_mean[ordinary])
    np.testing.assert_allclose(std[ordinary], plain_std[ordinary])


@pytest.mark.parametrize("encoder", ["pointwise", "both"])
def test_columns_after_the_image_reach_the_head_as_they_are(encoder: str) -> None:
    settings = posterior_fit.DEFAULT_IMAGES.replace(encoder=encoder)
    rng = np.random.default_rng(1)
    images = rng.uniform(0, 1, (5, 507)).astype(np.float32)
    extra = rng.normal(size=(5, 6)).astype(np.float32)
    features = posterior_fit.head_features(507 + 6, SHAPE, settings)
    assert features == posterior_fit.head_features(507, SHAPE, settings) + 6
    params = posterior_fit.initial_params(rng, features, 2, SHAPE, settings)
    both = core.posterior_features(params, np.concatenate([images, extra], 1), SHAPE, encoder)
    alone = core.posterior_features(params, images, SHAPE, encoder)
    np.testing.assert_allclose(both, np.concatenate([alone, extra], 1), rtol=1e-6)


def _moving_agent(n: int, seed: int, noise: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Skills that move the white sprite (with a little noise), on QR backgrounds."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    where = np.clip(0.8 * z + noise * rng.standard_normal((n, 2)), -1, 1).astype(np.float32)
    return z, qr_code.flatten(qr_code.draw_agent(qr_backgrounds(n, seed + 1), where))


def test_a_short_image_fit_reads_the_agent_from_the_moments() -> None:
    """The moments hand the head the agent's exact position: a fit too short for the encoder to
    place the sprite precisely reads far more from them (measured: 6.5 against 3.1 nats)."""
    z, flat = _moving_agent(1000, 11, noise=0.01)
    short = "default:encoder=pointwise,max_steps=80,min_steps=80,head_steps=0,eval_every=40"
    results = {
        moments: evaluation.score_samples(
            z, flat, 2.0, 2, 0, fit=f"{short},blend_moments={moments}", image_shape=SHAPE
        )
        for moments in (0, 1)
    }
    assert results[1].fit["blend_moments"] == 1 and results[0].fit["blend_moments"] == 0
    assert results[1].nats > results[0].nats + 1.5


def test_both_backends_take_the_same_steps_with_the_moments() -> None:
    z, flat = _moving_agent(400, 21)
    results = [
        evaluation.score_samples(
            z, flat, 2.0, 2, seed=4, steps=6, eval_every=3, image_shape=SHAPE,
            backend=backend, fit="default:blend_moments=1",
        )
        for backend in ("jax", "torch")
    ]
    assert results[0].blend_colours == [[1.0, 1.0, 1.0]]
    assert results[0].best_step == results[1].best_step
    np.testing.assert_allclose(results[1].test_log_q, results[0].test_log_q, rtol=1e-3, atol=1e-3)


def test_the_fit_setting_is_checked() -> None:
    assert posterior_fit.get_fit("default:blend_moments=0", images=True).blend_moments == 0
    for bad in ("-1", "2", "yes"):
        with pytest.raises(posterior_fit.UnknownFitError):
            posterior_fit.get_fit(f"default:blend_moments={bad}", images=True)


def test_image_records_from_before_the_moments_are_scored_again() -> None:
    from opeb_cli.report import is_default_fit

    images = posterior_fit.DEFAULT_IMAGES.summary()
    assert images["blend_moments"] == 1 and images["encoder"] == "pointwise"
    assert is_default_fit(images)
    # an image eval.json written before the setting, or by `maps` (the image default before
    # it), read other nats: `opeb report` evaluates it again; a flat one stays current
    assert not is_default_fit({k: v for k, v in images.items() if k != "blend_moments"})
    maps = posterior_fit.get_fit("maps", images=True)
    assert maps.blend_moments == 0 and maps.encoder == "both" and maps.blend_maps == 2
    assert not is_default_fit(maps.summary())
    flat = posterior_fit.DEFAULT.summary()
    del flat["blend_moments"]
    assert is_default_fit(flat)
