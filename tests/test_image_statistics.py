"""The image posterior's second reading of each image, standardised by its own pixels.

``FitSettings.image_statistics`` (1) has the encoders' first layers read every channel twice: as
it is, and minus its image's mean over the pixels, over its std (instance normalisation); (2)
has every encoder layer read its input maps so. The second reading does not change when an
image's colours are shifted and scaled per channel, which is what lets a layer read a sprite
against a background whose colours are drawn per image.
"""

from __future__ import annotations

import numpy as np
import pytest

from backends import core
from opeb_cli import posterior_fit

SHAPE = (13, 13, 3)


def _params(settings: posterior_fit.FitSettings) -> dict[str, posterior_fit.Layers]:
    features = posterior_fit.head_features(507, SHAPE, settings)
    return posterior_fit.initial_params(np.random.default_rng(5), features, 2, SHAPE, settings)


def test_the_second_reading_ignores_each_images_colour_shift_and_scale() -> None:
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 1, (4, 169, 3)).astype(np.float32)
    scale = rng.uniform(0.5, 2.0, (4, 1, 3)).astype(np.float32)
    shift = rng.uniform(-1, 1, (4, 1, 3)).astype(np.float32)
    both = core.with_image_statistics(np, pixels, 6)
    moved = core.with_image_statistics(np, pixels * scale + shift, 6)
    assert both.shape == (4, 169, 6)
    np.testing.assert_allclose(both[..., :3], pixels)  # the pixels as they are, first
    np.testing.assert_allclose(moved[..., 3:], both[..., 3:], atol=1e-4)
    np.testing.assert_allclose(both[..., 3:].mean(axis=1), 0.0, atol=1e-5)
    np.testing.assert_allclose(both[..., 3:].std(axis=1), 1.0, atol=1e-3)
    # an encoder whose first layer reads the channels once sees them unchanged (the training
    # abstractions' encoders, and fits without the setting)
    assert core.with_image_statistics(np, pixels, 3) is pixels


@pytest.mark.parametrize("level", [1, 2])
@pytest.mark.parametrize("encoder", ["pointwise", "keypoints", "both"])
def test_encoders_with_statistics_read_both_and_agree_across_frameworks(
    encoder: str, level: int
) -> None:
    settings = posterior_fit.DEFAULT_IMAGES.replace(encoder=encoder, image_statistics=level)
    params = _params(settings)
    encoders = [layers for name, layers in params.items() if name in ("encoder", "keypoints")]
    assert encoders and all(layers[0][0].shape[-2] == 6 for layers in encoders)
    # level 2: every later layer reads its input maps twice too
    for layers in encoders:
        for (previous, _), (weight, _) in zip(layers[:-1], layers[1:]):
            assert weight.shape[-2] == previous.shape[-1] * (2 if level == 2 else 1)
    x = np.random.default_rng(1).uniform(0, 1, (6, 507)).astype(np.float32)
    reference = core.posterior_features(params, x, SHAPE, encoder)
    # the features depend on the second reading: zeroing its weights moves them
    cut = {
        name: [(w[..., :3, :], b), *rest] if name in ("encoder", "keypoints") else layers
        for name, layers in params.items()
        for (w, b), *rest in [layers]
    }
    assert np.max(np.abs(core.posterior_features(cut, x, SHAPE, encoder) - reference)) > 1e-3
    for framework in ("jax", "torch"):
        module = pytest.importorskip(framework)
        if framework == "jax":
            to = module.numpy.asarray
        else:
            to = module.as_tensor
        moved = {name: [(to(w), to(b)) for w, b in layers] for name, layers in params.items()}
        features = np.asarray(core.posterior_features(moved, to(x), SHAPE, encoder))
        np.testing.assert_allclose(features, reference, rtol=1e-4, atol=1e-5)


def test_image_records_from_before_the_statistics_are_scored_again() -> None:
    from opeb_cli.report import is_default_fit

    images = posterior_fit.DEFAULT_IMAGES.summary()
    assert posterior_fit.DEFAULT_IMAGES.image_statistics == 1 and is_default_fit(images)
    # an image eval.json written before the setting (or by `plain`, the image default before
    # it) read other nats: `opeb report` evaluates it again; a flat one stays current
    older = {key: value for key, value in images.items() if key != "image_statistics"}
    assert not is_default_fit(older)
    plain = posterior_fit.get_fit("plain", images=True)
    assert plain.image_statistics == 0 and plain.max_steps == 3000
    assert not is_default_fit(plain.summary())
    flat = posterior_fit.DEFAULT.summary()
    del flat["image_statistics"]
    assert is_default_fit(flat)
