"""The image posterior encodes, validates and scores its images block by block.

Both backends run the encoder over ``posterior_fit.ENCODE_BLOCK`` images at a time (JAX pads the
last block inside one compiled function); the features, and the densities read from them, must
be those of the whole batch encoded at once, with no padded row leaking into a real one.
"""

from __future__ import annotations

import numpy as np
import pytest

from backends import core
from opeb_cli import posterior_fit

SHAPE = (13, 13, 3)
ROWS = 2 * posterior_fit.ENCODE_BLOCK + 37  # two whole blocks and a short one


def _setup() -> tuple[dict, np.ndarray, np.ndarray, posterior_fit.FitSettings]:
    settings = posterior_fit.MAPS_IMAGES  # both encoders side by side
    rng = np.random.default_rng(5)
    features = posterior_fit.head_features(507, SHAPE, settings)
    params = posterior_fit.initial_params(rng, features, 2, SHAPE, settings)
    x = rng.uniform(0, 1, (ROWS, 507)).astype(np.float32)
    u = rng.uniform(-0.5, 0.5, (ROWS, 2)).astype(np.float32)
    return params, x, u, settings


def _trainer(backend: str):
    if backend == "jax":
        from backends.jax.posterior import JaxPosteriorTrainer

        return JaxPosteriorTrainer
    pytest.importorskip("torch")
    from backends.torch.posterior import TorchPosteriorTrainer

    return TorchPosteriorTrainer


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_block_by_block_features_are_the_whole_batch_features(backend: str) -> None:
    params, x, u, settings = _setup()
    trainer = _trainer(backend)(params, (x, u), (x, u), SHAPE, settings)
    whole = core.posterior_features(params, x, SHAPE, settings.encoder)
    blocks = trainer.features(trainer.snapshot(), x)
    assert blocks.shape == whole.shape == (ROWS, 80)
    np.testing.assert_allclose(blocks, whole, rtol=1e-4, atol=1e-5)
    # each row's features are its own: encoding one row alone gives the same
    np.testing.assert_allclose(
        trainer.features(trainer.snapshot(), x[-1:]), whole[-1:], rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_validation_and_scoring_read_the_block_features(backend: str) -> None:
    params, x, u, settings = _setup()
    trainer = _trainer(backend)(params, (x, u), (x, u), SHAPE, settings)
    features = core.posterior_features(params, x, SHAPE, "both")
    head = core.mlp_apply(params["head"], features, "relu")
    mean, log_std = core.gaussian_head(head)
    from scipy.special import log_ndtr

    expected = core.posterior_log_prob(
        u, mean, log_std, settings.head, posterior_fit.SKILL_HALF_WIDTH, log_ndtr, 1.0, True
    )
    log_q = trainer.log_prob(trainer.snapshot(), x, u)
    np.testing.assert_allclose(log_q, expected, rtol=1e-4, atol=1e-4)
    terms = trainer.log_prob_terms(trainer.snapshot(), x, u)
    np.testing.assert_allclose(terms.sum(axis=1), log_q, rtol=1e-5, atol=1e-5)
    assert trainer.validation_score() == pytest.approx(float(np.mean(expected)), abs=1e-4)
