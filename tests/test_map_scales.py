"""The image posterior's learned scale of each encoder map (``FitSettings.map_scale``).

The scale is a reparametrisation, not a new family: scaling the maps by ``exp(s)`` equals
scaling the last layer's weights and bias by the same factor. What changes is how Adam moves
it (by factors), and the fit must actually train it, in both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from backends import core
from opeb_cli import posterior_fit
from opeb_cli.report import is_default_fit

SHAPE = (13, 13, 3)


def _params(map_scale: float) -> dict[str, posterior_fit.Layers]:
    # both encoders side by side (the image fit before the maps' moments), each with its scales
    settings = posterior_fit.MAPS_IMAGES.replace(map_scale=map_scale)
    features = posterior_fit.head_features(507, SHAPE, settings)
    return posterior_fit.initial_params(np.random.default_rng(3), features, 2, SHAPE, settings)


def test_the_image_default_starts_each_map_at_scale_four() -> None:
    params = _params(posterior_fit.DEFAULT_IMAGES.map_scale)
    assert posterior_fit.DEFAULT_IMAGES.map_scale == 4.0
    ((first, second),) = params["map_scales"]
    assert first.shape == (16,) and second.shape == (16,)
    np.testing.assert_allclose(np.exp(first), 4.0, rtol=1e-6)
    np.testing.assert_allclose(np.exp(second), 4.0, rtol=1e-6)
    assert "map_scales" not in _params(0.0)
    # flat observations have no maps
    flat = posterior_fit.initial_params(
        np.random.default_rng(3), 8, 2, None, posterior_fit.DEFAULT_IMAGES
    )
    assert set(flat) == {"head"}


def test_scaling_the_maps_is_scaling_the_last_layers() -> None:
    params = _params(1.0)
    rng = np.random.default_rng(0)
    log_first = rng.normal(size=16).astype(np.float32)
    log_second = rng.normal(size=16).astype(np.float32)
    params["map_scales"] = [(log_first, log_second)]
    x = rng.uniform(0, 1, (5, 507)).astype(np.float32)
    scaled = core.posterior_features(params, x, SHAPE, "both")

    def folded(layers: posterior_fit.Layers, log_scale: np.ndarray) -> posterior_fit.Layers:
        *rest, (weight, bias) = layers
        factor = np.exp(log_scale)
        return [*rest, (weight * factor, bias * factor)]

    plain = {
        "encoder": folded(params["encoder"], log_first),
        "keypoints": folded(params["keypoints"], log_second),
    }
    np.testing.assert_allclose(
        scaled, core.posterior_features(plain, x, SHAPE, "both"), rtol=1e-4, atol=1e-5
    )
    # and the scale is not a no-op: a sharper soft-argmax moves the keypoints
    unscaled = core.posterior_features(
        {"encoder": params["encoder"], "keypoints": params["keypoints"]}, x, SHAPE, "both"
    )
    assert np.max(np.abs(scaled - unscaled)) > 1e-2


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_the_fit_learns_the_scales(backend: str) -> None:
    pytest.importorskip(backend)
    import importlib

    fitter = importlib.import_module(f"backends.{backend}.posterior")
    rng = np.random.default_rng(1)
    z = rng.uniform(-0.5, 0.5, (300, 2)).astype(np.float32)
    x = rng.uniform(0, 1, (300, 507)).astype(np.float32)
    settings = posterior_fit.MAPS_IMAGES.replace(
        max_steps=40, min_steps=40, eval_every=20, head_steps=0
    )
    fitted = fitter.fit_posterior((x[:200], z[:200]), (x[200:], z[200:]), 0, settings, SHAPE)
    ((first, second),) = fitted.params["map_scales"]
    moved = [np.abs(np.asarray(v.detach() if hasattr(v, "detach") else v) - math.log(4.0))
             for v in (first, second)]
    assert fitted.best_step > 0
    assert all(m.max() > 1e-3 for m in moved)


def test_a_flat_record_from_before_the_setting_is_still_the_default() -> None:
    flat = posterior_fit.DEFAULT.summary()
    images = posterior_fit.DEFAULT_IMAGES.summary()
    assert is_default_fit(flat) and is_default_fit(images)
    del flat["map_scale"]
    assert is_default_fit(flat)
    # an image evaluation written before the scales read other nats: it is not current
    older_images = {key: value for key, value in images.items() if key != "map_scale"}
    assert not is_default_fit(older_images)
    assert not is_default_fit({**images, "map_scale": 0.0})
