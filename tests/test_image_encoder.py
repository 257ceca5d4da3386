"""The image path: the shared pointwise encoder with its spatial soft-argmax, and the protocol's
image posterior on ``qr-nav``, which must find the agent on a background redrawn per skill."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from backends import core
from environments import get_environment
from opeb_cli import evaluation


def test_soft_argmax_of_one_hot_pixel_is_its_coordinates() -> None:
    maps = np.full((1, 13 * 13, 2), -50.0, np.float32)
    maps[0, 0 * 13 + 12, 0] = 50.0  # row 0 (y = -1), column 12 (x = 1)
    maps[0, 6 * 13 + 3, 1] = 50.0  # row 6 (y = 0), column 3 (x = -0.5)
    coords = core.spatial_soft_argmax(maps, 13, 13)
    np.testing.assert_allclose(coords, [[1.0, -0.5, -1.0, 0.0]], atol=1e-5)


def test_soft_argmax_of_a_flat_map_is_the_centre() -> None:
    coords = core.spatial_soft_argmax(np.zeros((3, 5 * 7, 4), np.float32), 5, 7)
    np.testing.assert_allclose(coords, np.zeros((3, 8)), atol=1e-6)


def test_pixel_encoder_agrees_on_numpy_and_jax() -> None:
    rng = np.random.default_rng(0)
    layers = [
        (rng.normal(size=(3, 8)).astype(np.float32), rng.normal(size=8).astype(np.float32)),
        (rng.normal(size=(8, 4)).astype(np.float32), rng.normal(size=4).astype(np.float32)),
    ]
    x = rng.random((5, 507), dtype=np.float32)
    on_numpy = core.pixel_encoder_apply(layers, x, (13, 13, 3))
    jax_layers = [(jnp.asarray(w), jnp.asarray(b)) for w, b in layers]
    on_jax = core.pixel_encoder_apply(jax_layers, jnp.asarray(x), (13, 13, 3))
    assert on_numpy.shape == (5, 8)
    np.testing.assert_allclose(on_numpy, np.asarray(on_jax), rtol=1e-4, atol=1e-5)


class SpreadSkillset:
    """A hand-made ``qr-nav`` skillset: each skill walks straight to ``clip(4 z)``."""

    env = get_environment("qr-nav")
    side = 1.0

    def sample_skills(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)

    def actions(self, z: np.ndarray) -> np.ndarray:
        return np.tile(np.clip(0.8 * z, -0.4, 0.4), (1, 5)).astype(np.float32)


@pytest.fixture(scope="module")
def qr_samples() -> evaluation.Samples:
    return evaluation.collect_samples(SpreadSkillset(), 2000, seed=0)


def test_image_posterior_finds_the_agent_where_a_flat_mlp_does_not(qr_samples) -> None:
    z, s_n = qr_samples.z, qr_samples.s_n
    image = evaluation.score_samples(z, s_n, 1.0, 2, seed=0, steps=300, image_shape=(13, 13, 3))
    flat = evaluation.score_samples(z, s_n, 1.0, 2, seed=0, steps=300)
    assert image.nats > 1.5, image.summary()
    assert image.nats > flat.nats + 1.0, (image.summary(), flat.summary())
