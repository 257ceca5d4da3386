"""The blend maps: each pixel read as a pure colour blended over one of its image's own colours.

:mod:`opeb_cli.blend_maps` finds each image's most frequent colours and, for every corner of the
colour cube, how much of that pure colour blended over one of them makes the pixel. On the QR
tasks' images the white map is the agent's bilinear weights and the black map the object's,
whatever the background; a background pixel reads 0 everywhere.
"""

from __future__ import annotations

import numpy as np
import pytest

from environments import qr_code
from opeb_cli import blend_maps, evaluation, posterior_fit

WHITE, BLACK = 7, 0  # the corners' order: black first, white last


def qr_backgrounds(n: int, seed: int) -> np.ndarray:
    """``n`` QR-task backgrounds: a random pattern of two random colours each."""
    rng = np.random.default_rng(seed)
    noise = {
        "pattern": rng.uniform(0, 1, (n, 13, 13)),
        "colours": rng.uniform(0, 1, (n, 2, 3)),
    }
    return qr_code.background(noise, np.float32)


def test_the_palette_is_each_images_most_frequent_colours_in_order() -> None:
    first, second, odd = (0.2, 0.5, 0.6), (0.7, 0.1, 0.3), (0.9, 0.9, 0.1)
    image = np.asarray([second] * 3 + [first] * 5 + [odd], np.float32)[None]
    other = np.asarray([odd] * 6 + [first] * 2 + [second], np.float32)[None]
    found = blend_maps.palette(np.concatenate([image, other]), 2)
    np.testing.assert_array_equal(found[0], np.asarray([first, second], np.float32))
    np.testing.assert_array_equal(found[1], np.asarray([odd, first], np.float32))


def test_the_white_map_is_the_agents_bilinear_weights_on_any_background() -> None:
    rng = np.random.default_rng(3)
    position = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    image = qr_code.draw_agent(qr_backgrounds(64, 4), position).reshape(64, 169, 3)
    maps = blend_maps.blend_maps(image, 2)
    weights = qr_code.bilinear_weights(position).reshape(64, 169)
    assert maps.shape == (64, 169, 8)
    np.testing.assert_allclose(maps[..., WHITE], weights, atol=1e-4)
    # where no sprite is, every map reads 0
    assert np.all(maps[weights == 0] == 0)


def test_the_black_map_reads_the_object_and_the_white_one_the_agent() -> None:
    rng = np.random.default_rng(5)
    agent = rng.uniform(-1, -0.2, (32, 2)).astype(np.float32)
    thing = rng.uniform(0.2, 1, (32, 2)).astype(np.float32)  # apart, so neither covers the other
    image = qr_code.draw_agent(qr_code.draw_object(qr_backgrounds(32, 6), thing), agent)
    maps = blend_maps.blend_maps(image.reshape(32, 169, 3), 2)
    for corner, where in ((WHITE, agent), (BLACK, thing)):
        weights = qr_code.bilinear_weights(where).reshape(32, 169)
        np.testing.assert_allclose(maps[..., corner][weights > 0], weights[weights > 0], atol=1e-4)
        # elsewhere 0, but for the rare pixel whose blend also fits the other pure colour over
        # the other background colour within the tolerance
        assert np.mean(np.abs(maps[..., corner] - weights) > 1e-4) < 0.002


def test_each_image_is_read_alone_whatever_the_batch_and_its_chunks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    position = np.random.default_rng(7).uniform(-1, 1, (20, 2)).astype(np.float32)
    image = qr_code.draw_agent(qr_backgrounds(20, 8), position).reshape(20, 169, 3)
    whole = blend_maps.blend_maps(image, 2)
    order = np.random.default_rng(9).permutation(20)
    np.testing.assert_array_equal(blend_maps.blend_maps(image[order], 2), whole[order])
    monkeypatch.setattr(blend_maps, "CHUNK", 3)
    seen: list[tuple[int, int]] = []
    chunked = blend_maps.blend_maps(image, 2, lambda done, total: seen.append((done, total)))
    np.testing.assert_array_equal(chunked, whole)
    assert seen[-1] == (20, 20) and len(seen) == 7


def test_the_active_maps_join_each_pixels_channels() -> None:
    position = np.zeros((5, 2), np.float32)
    flat = qr_code.flatten(qr_code.draw_agent(qr_backgrounds(5, 10), position))
    joined, shape, colours = blend_maps.with_blend_maps(flat, (13, 13, 3), 2)
    # only the white map lights up: the agent's
    assert colours == [[1.0, 1.0, 1.0]]
    assert shape == (13, 13, 4) and joined.shape == (5, 169 * 4)
    pixels = joined.reshape(5, 169, 4)
    np.testing.assert_array_equal(pixels[..., :3], flat.reshape(5, 169, 3))
    centre = 6 * 13 + 6  # the origin is the middle pixel, the agent wholly on it
    np.testing.assert_allclose(pixels[:, centre, 3], 1.0, atol=1e-5)
    assert np.count_nonzero(pixels[..., 3]) == 5


def test_maps_that_rarely_light_up_are_not_read() -> None:
    rng = np.random.default_rng(13)
    agent = rng.uniform(-1, 1, (40, 2)).astype(np.float32)
    thing = rng.uniform(-1, 1, (40, 2)).astype(np.float32)
    both = qr_code.draw_agent(qr_code.draw_object(qr_backgrounds(40, 14), thing), agent)
    _, shape, colours = blend_maps.with_blend_maps(qr_code.flatten(both), (13, 13, 3), 2)
    assert colours == [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]] and shape == (13, 13, 5)
    # the rows that choose: images of the agent alone keep only its map
    alone = qr_code.flatten(qr_code.draw_agent(qr_backgrounds(40, 15), agent))
    mixed = np.concatenate([qr_code.flatten(both), alone])
    _, _, chosen = blend_maps.with_blend_maps(mixed, (13, 13, 3), 2, np.arange(40, 80))
    assert chosen == [[1.0, 1.0, 1.0]]
    # noise is no blend over a few colours: no map is read, the images stay as they are
    noise = rng.uniform(0, 1, (40, 507)).astype(np.float32)
    same, shape, colours = blend_maps.with_blend_maps(noise, (13, 13, 3), 2)
    assert colours == [] and shape == (13, 13, 3)
    np.testing.assert_array_equal(same, noise)


def test_grey_images_get_two_maps_and_wide_ones_are_refused() -> None:
    assert blend_maps.map_count(1) == 2 and blend_maps.map_count(3) == 8
    grey = np.full((2, 9, 1), 0.3, np.float32)
    grey[:, 4] = 0.3 * 0.5 + 0.5  # half white over the grey
    maps = blend_maps.blend_maps(grey, 1)
    np.testing.assert_allclose(maps[:, 4, 1], 0.5, atol=1e-6)
    assert np.all(maps[:, [0, 1, 2, 3, 5, 6, 7, 8]] == 0)
    with pytest.raises(blend_maps.BlendMapsError, match="blend_maps=0"):
        blend_maps.blend_maps(np.zeros((1, 4, 4), np.float32), 2)
    # an evaluation of such images reads them as they are, with no maps
    wide = np.full((3, 2 * 2 * 4), 0.5, np.float32)
    same, shape, colours = blend_maps.with_blend_maps(wide, (2, 2, 4), 2)
    assert colours == [] and shape == (2, 2, 4)
    np.testing.assert_array_equal(same, wide)


def test_the_fit_setting_is_checked() -> None:
    assert posterior_fit.get_fit("default:blend_maps=0", images=True).blend_maps == 0
    assert posterior_fit.get_fit("default:blend_maps=3", images=True).blend_maps == 3
    for bad in ("-1", "9", "two"):
        with pytest.raises(posterior_fit.UnknownFitError):
            posterior_fit.get_fit(f"default:blend_maps={bad}", images=True)


def test_an_image_fit_reads_the_maps_and_says_so() -> None:
    """A skill that only moves the white sprite: with the maps, a short fit reads it."""
    rng = np.random.default_rng(11)
    n = 600
    z = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    where = np.clip(0.8 * z + 0.05 * rng.standard_normal((n, 2)), -1, 1).astype(np.float32)
    flat = qr_code.flatten(qr_code.draw_agent(qr_backgrounds(n, 12), where))
    fit = "default:blend_maps=2,max_steps=60,min_steps=60,head_steps=0,eval_every=30"
    seen: list[str] = []
    result = evaluation.score_samples(
        z, flat, 2.0, 2, 0, fit=fit, image_shape=(13, 13, 3),
        progress=lambda phase, done, total, detail="": seen.append(phase),
    )
    assert result.fit["blend_maps"] == 2 and result.blend_colours == [[1.0, 1.0, 1.0]]
    assert "maps" in seen and seen.index("maps") < seen.index("fit")
    assert np.isfinite(result.nats)


def test_image_records_from_before_the_maps_are_scored_again() -> None:
    from opeb_cli.report import is_default_fit

    images = posterior_fit.DEFAULT_IMAGES.summary()
    assert images["blend_maps"] == 2 and is_default_fit(images)
    # an image eval.json written before the setting (or by `pixels`, the image default before
    # it) read other nats: `opeb report` evaluates it again; a flat one stays current
    assert not is_default_fit({k: v for k, v in images.items() if k != "blend_maps"})
    pixels = posterior_fit.get_fit("pixels", images=True)
    assert pixels.blend_maps == 0 and pixels.image_statistics == 1
    assert not is_default_fit(pixels.summary())
    flat = posterior_fit.DEFAULT.summary()
    del flat["blend_maps"]
    assert is_default_fit(flat)
