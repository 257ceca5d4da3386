"""Each skill coordinate's share of the nats (``EvalResult.nats_per_coordinate``).

The evaluation posterior is diagonal, so ``I^V = H(Z) + mean log q(z | s_n)`` is a sum over skill
coordinates of ``H(Z_i) + mean log q(z_i | s_n)``. On a channel where the observation carries
one coordinate and not the other, the split must say so: the observed coordinate near its
closed-form information, the other near 0, the two summing to the nats, on both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from opeb_cli import evaluation

SIDE = 2.0
NOISE = 0.05  # the observation's noise on the carried coordinate (side 2: u's noise 0.025)
FIT = "default:max_steps=1500,min_steps=1500"


def one_coordinate_channel(n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Skills uniform on the square of side ``SIDE``; ``s = (z_0 + noise, noise)``."""
    rng = np.random.default_rng(3)
    z = rng.uniform(-SIDE / 2, SIDE / 2, size=(n, 2)).astype(np.float32)
    s = np.stack([z[:, 0] + NOISE * rng.standard_normal(n), rng.standard_normal(n)], axis=1)
    return z, s.astype(np.float32)


def carried_information() -> float:
    """``I(z_0; s_0) = H(s_0) - H(s_0 | z_0)`` for ``z_0`` uniform on ``[-SIDE/2, SIDE/2]`` and
    ``s_0 = z_0 + N(0, NOISE^2)``, with ``H(s_0)`` integrated on a fine grid (the edges, where
    the box itself tells ``z_0``, lift it above ``log SIDE`` minus the noise's entropy)."""
    erf = np.vectorize(math.erf)

    def ndtr(x: np.ndarray) -> np.ndarray:
        return 0.5 * (1.0 + erf(x / math.sqrt(2.0)))

    grid = np.linspace(-SIDE / 2 - 8 * NOISE, SIDE / 2 + 8 * NOISE, 200_001)
    density = (ndtr((grid + SIDE / 2) / NOISE) - ndtr((grid - SIDE / 2) / NOISE)) / SIDE
    terms = np.where(density > 0, -density * np.log(np.maximum(density, 1e-300)), 0.0)
    entropy = float(np.sum(terms) * (grid[1] - grid[0]))
    return entropy - 0.5 * math.log(2 * math.pi * math.e * NOISE**2)


@pytest.fixture(scope="module")
def scored() -> dict[str, evaluation.EvalResult]:
    z, s = one_coordinate_channel()
    return {
        backend: evaluation.score_samples(z, s, SIDE, 2, 0, fit=FIT, backend=backend)
        for backend in ("jax", "torch")
    }


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_the_split_finds_the_carried_coordinate_and_the_empty_one(scored, backend) -> None:
    result = scored[backend]
    carried, empty = result.nats_per_coordinate
    assert sum(result.nats_per_coordinate) == pytest.approx(result.nats, abs=1e-4)
    assert abs(empty) < 0.05  # the observation says nothing of z_1
    # a lower bound on the carried information (up to the held-out split's sampling error of
    # a few hundredths), and close to it
    assert carried_information() - 0.2 < carried < carried_information() + 0.06


def test_both_backends_split_alike(scored) -> None:
    jax_split = np.array(scored["jax"].nats_per_coordinate)
    torch_split = np.array(scored["torch"].nats_per_coordinate)
    assert np.max(np.abs(jax_split - torch_split)) < 0.03
