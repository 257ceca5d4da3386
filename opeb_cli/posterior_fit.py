"""The evaluation posterior's fit, framework-neutral: network, initial weights, minibatches, best.

:mod:`opeb_cli.evaluation` owns the protocol (samples, split, standardisation, nats). This module
owns everything of the posterior fit that is the same whatever framework runs it:

- the network: a ReLU MLP ``HIDDEN`` wide ending in a Gaussian head (mean, log std), after, for
  image observations, the pointwise convolutional encoder of
  :func:`backends.core.pixel_encoder_apply` (``ENCODER_CHANNELS`` 1x1 ReLU convolutions and a
  spatial soft-argmax);
- its initial weights and biases, uniform in ``+-1/sqrt(fan_in)``, and every minibatch's indices
  (drawn with replacement), all from one NumPy generator seeded by the evaluation seed;
- the loop: Adam with step ``LEARNING_RATE`` in chunks of ``eval_every`` steps, keeping the
  parameters with the best mean validation log-likelihood.

A backend (``backends.<name>.posterior``) only runs the Adam steps and the log-densities in its
framework (:class:`PosteriorTrainer`). Both backends therefore follow the same optimisation from
the same start on the same minibatches, and differ only by float32 rounding: the same checkpoint
and seed give the same nats under either backend, well within the standard error.

Measured on ``qr-nav`` (README): a hand-made skillset scores 0.47 nats with an MLP on the flat
image and 3.8 with the encoder (20,000 samples, 2,000 steps). Measured on four-rooms: with zero
biases the ReLU kinks all start at the origin and the hand-made skillset needs two to three times
as many steps to reach its score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

HIDDEN = (256, 256, 256)
LEARNING_RATE = 1e-3
FINAL_FRACTION = 0.0
ENCODER_CHANNELS = (16, 16)
STREAM_TAG = 0x0E7A2  # the posterior fit's NumPy stream, apart from the protocol's sampling

Layers = list[tuple[np.ndarray, np.ndarray]]


class PosteriorTrainer(Protocol):
    """What a backend offers: Adam steps on ``-log q(u | x)`` and the log-density."""

    def run(self, indices: np.ndarray, rates: np.ndarray) -> None:
        """One Adam step per row of ``indices`` ``[steps, batch]`` (rows of the training set),
        step ``t`` with step size ``rates[t]``."""

    def validation_score(self) -> float:
        """Mean ``log q(u | x)`` over the validation set, with the current parameters."""

    def snapshot(self) -> Any:
        """A copy of the current parameters, unaffected by later steps."""

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats (float64) under the parameters ``params``."""


@dataclass(frozen=True)
class FittedPosterior:
    """The best parameters found, the step they were found at, and the backend that scores."""

    trainer: PosteriorTrainer
    params: Any
    best_step: int

    def log_prob(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats."""
        return self.trainer.log_prob(self.params, x, u)


def initial_params(
    rng: np.random.Generator,
    features: int,
    skill_dim: int,
    image_shape: tuple[int, int, int] | None,
) -> dict[str, Layers]:
    """``{"head": MLP layers}`` plus ``"encoder"`` for images, as float32 ``(W [in, out], b)``."""
    params = {"head": _uniform_layers(rng, (features, *HIDDEN, 2 * skill_dim))}
    if image_shape is not None:
        params["encoder"] = _uniform_layers(rng, (image_shape[2], *ENCODER_CHANNELS))
    return params


def head_features(x_dim: int, image_shape: tuple[int, int, int] | None) -> int:
    """Width of the MLP's input: the flat observation, or the encoder's ``2 x C`` coordinates."""
    return 2 * ENCODER_CHANNELS[-1] if image_shape is not None else x_dim


def fit(
    make_trainer: Any,
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    seed: int,
    steps: int,
    batch: int,
    eval_every: int,
    image_shape: tuple[int, int, int] | None = None,
) -> FittedPosterior:
    """Fit ``q(u | x)`` on ``train`` ``(x, u)`` and keep the parameters best on ``valid``.

    ``make_trainer(params, train, valid, image_shape)`` is the backend's trainer factory.
    """
    image_shape = tuple(image_shape) if image_shape is not None else None
    rng = np.random.default_rng([STREAM_TAG, seed])
    params = initial_params(
        rng, head_features(train[0].shape[1], image_shape), train[1].shape[1], image_shape
    )
    trainer = make_trainer(params, train, valid, image_shape)
    rates = learning_rates(steps)
    best, best_score, best_step, done = trainer.snapshot(), -math.inf, 0, 0
    for chunk in chunks(steps, eval_every):
        indices = rng.integers(0, len(train[0]), size=(chunk, batch), dtype=np.int32)
        trainer.run(indices, rates[done : done + chunk])
        done += chunk
        score = trainer.validation_score()
        if score > best_score:
            best, best_score, best_step = trainer.snapshot(), score, done
    return FittedPosterior(trainer, best, best_step)


def learning_rates(steps: int) -> np.ndarray:
    """Adam's step size per step: ``LEARNING_RATE`` cosine-decayed to ``FINAL_FRACTION`` of it."""
    t = np.arange(steps, dtype=np.float64) / max(steps, 1)
    shape = FINAL_FRACTION + (1.0 - FINAL_FRACTION) * 0.5 * (1.0 + np.cos(np.pi * t))
    return (LEARNING_RATE * shape).astype(np.float32)


def chunks(steps: int, every: int) -> list[int]:
    """``steps`` cut into runs of ``every`` (the validation checks), the remainder last."""
    return [every] * (steps // every) + ([steps % every] if steps % every else [])


def _uniform_layers(rng: np.random.Generator, sizes: tuple[int, ...]) -> Layers:
    layers = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(n_in)
        weight = rng.uniform(-bound, bound, (n_in, n_out)).astype(np.float32)
        bias = rng.uniform(-bound, bound, (n_out,)).astype(np.float32)
        layers.append((weight, bias))
    return layers
