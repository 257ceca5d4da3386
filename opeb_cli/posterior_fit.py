"""The evaluation posterior's fit, framework-neutral: settings, initial weights, minibatches, best.

:mod:`opeb_cli.evaluation` owns the protocol (samples, split, standardisation, nats). This module
owns everything of the posterior fit that is the same whatever framework runs it:

- its settings (:class:`FitSettings`): the network, the optimiser's schedule, the batch, how
  often the validation split is scored and when the fit stops. Two are named in :data:`FITS`
  (flat observations) and :data:`IMAGE_FITS` (images): ``default`` and ``legacy`` (the fixed
  8,000-step fit the project used before, kept so that ``benchmarks/eval_speed.py`` can measure
  both side by side); flat observations also have ``polyak`` (:data:`POLYAK`, the weights'
  moving average);
- the network: a ReLU MLP ending in a Gaussian head (mean, log std), after, for image
  observations, an encoder: ``pointwise`` (the legacy 1x1 ReLU convolutions and a spatial
  soft-argmax, :func:`backends.core.pixel_encoder_apply`) or ``keypoints`` (3x3 and 1x1
  convolutions whose last maps each give a soft-argmax position and a peak value,
  :func:`backends.core.keypoint_encoder_apply`);
- its initial weights and biases, uniform in ``+-1/sqrt(fan_in)``, and every minibatch's indices
  (drawn with replacement), all from one NumPy generator seeded by the evaluation seed;
- the loop: AdamW steps (weight decay 0 is Adam) with a step size that optionally rises linearly
  for ``warmup`` steps and is then cosine-decayed, in chunks of ``eval_every`` steps, keeping the
  parameters with the best mean validation log-likelihood, and stopping once ``patience`` checks
  in a row (after ``min_steps``) found nothing better;
- optionally (``ema`` > 0) an exponential moving average of the weights (Polyak averaging), with
  the per-step decays of :func:`ema_decays`: the average, not the weights, is what the
  validation checks score, what is kept and what scores the held-out split; the optimiser's
  steps are the same with or without it.

A backend (``backends.<name>.posterior``) only runs the steps and the log-densities in its
framework (:class:`PosteriorTrainer`). Both backends therefore follow the same optimisation from
the same start on the same minibatches, stop at the same check, and differ only by float32
rounding: the same checkpoint and seed give the same nats under either backend, well within the
standard error.

Measured on ``qr-nav`` (README): a hand-made skillset scores 0.47 nats with an MLP on the flat
image and 3.8 with the pointwise encoder (20,000 samples, 2,000 steps). Measured on four-rooms:
with zero biases the ReLU kinks all start at the origin and the hand-made skillset needs two to
three times as many steps to reach its score. The default's measurements: ``docs/evaluation.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

STREAM_TAG = 0x0E7A2  # the posterior fit's NumPy stream, apart from the protocol's sampling

Layers = list[tuple[np.ndarray, np.ndarray]]
# progress(steps done, steps at most, best validation score so far): called after every check
FitProgress = Callable[[int, int, float], None]


@dataclass(frozen=True)
class FitSettings:
    """Everything that decides a posterior fit, besides the data and the seed."""

    name: str
    hidden: tuple[int, ...]
    encoder: Literal["pointwise", "keypoints"]  # used only for image observations
    encoder_channels: tuple[int, ...]  # the encoder's layers' output channels
    encoder_kernels: tuple[int, ...]  # keypoints: each layer's kernel, 3 (3x3) or 1 (1x1)
    learning_rate: float
    final_fraction: float  # the cosine schedule ends at this fraction of the learning rate
    weight_decay: float  # decoupled (AdamW); 0 is Adam
    batch: int
    max_steps: int  # the schedule's length, and the most steps the fit takes
    eval_every: int
    min_steps: int  # no early stop before this many steps
    patience: int  # checks in a row without a better validation score that stop it; 0: never
    warmup: int = 0  # steps of linear warm-up of the step size before the cosine decay
    # the decay of an exponential moving average (Polyak) of the weights, validated, kept and
    # scored in place of the weights themselves; 0: none (the weights are what is kept)
    ema: float = 0.0
    activation: Literal["relu", "silu"] = "relu"  # the MLP's, between its layers

    def replace(self, **changes: Any) -> FitSettings:
        """A copy with ``changes``; the name gets a ``*`` when anything changed."""
        if changes and "name" not in changes:
            changes["name"] = self.name.rstrip("*") + "*"
        return dataclasses.replace(self, **changes)

    def summary(self) -> dict[str, Any]:
        """The settings as plain JSON (tuples as lists)."""
        return {
            key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(self).items()
        }


LEGACY = FitSettings(
    name="legacy",
    hidden=(256, 256, 256),
    encoder="pointwise",
    encoder_channels=(16, 16),
    encoder_kernels=(1, 1),
    learning_rate=1e-3,
    final_fraction=0.0,
    weight_decay=0.0,
    batch=512,
    max_steps=8000,
    eval_every=200,
    min_steps=8000,
    patience=0,
)
DEFAULT = FitSettings(
    name="default",
    hidden=(256, 256, 256),
    encoder="pointwise",
    encoder_channels=(16, 16),
    encoder_kernels=(1, 1),
    learning_rate=2e-3,
    final_fraction=0.0,
    weight_decay=1e-4,
    batch=128,
    max_steps=6000,
    eval_every=100,
    min_steps=4500,
    patience=5,
)
# Images: each step also runs the encoder, so fewer, larger steps keep the fit within its time.
# The keypoint encoder (encoder="keypoints", encoder_kernels=(3, 1, 1), encoder_channels=(16, 16,
# 16)) reads 0.53 nats more on a qr-nav checkpoint but 1.7 less on a qr-pick-place one
# (docs/evaluation.md), so the pointwise encoder stays the default.
DEFAULT_IMAGES = DEFAULT.replace(
    name="default", learning_rate=4e-3, max_steps=5000, min_steps=3800
)
# Flat observations only: the default's network with the weights' moving average (ema) scored in
# their place, minibatches of 64 and checks every 200 steps. Side by side (docs/evaluation.md) it
# read 0.005 nats below the legacy fit on a four-rooms checkpoint in a thirteenth of its time, but
# 0.033 and 0.072 below on a four-rooms-pick-place one (evaluation seeds 0 and 1; 4.6 and 3.8
# times faster), so it is selectable, not the default; not measured on images.
POLYAK = DEFAULT.replace(
    name="polyak", ema=0.999, batch=64, max_steps=6000, min_steps=4500, eval_every=200
)
FITS = {"default": DEFAULT, "legacy": LEGACY, "polyak": POLYAK}
IMAGE_FITS = {"default": DEFAULT_IMAGES, "legacy": LEGACY}


class UnknownFitError(ValueError):
    """A fit name that :data:`FITS` does not hold."""


def get_fit(fit: str | FitSettings, images: bool = False) -> FitSettings:
    """The settings named ``fit`` for flat (or, with ``images``, image) observations, or ``fit``
    itself when it already is settings."""
    if isinstance(fit, FitSettings):
        return fit
    fits = IMAGE_FITS if images else FITS
    try:
        return fits[fit]
    except KeyError:
        kind = "image observations" if images else "flat observations"
        raise UnknownFitError(
            f"unknown fit {fit!r} for {kind}; choose one of: {', '.join(fits)}"
        ) from None


class PosteriorTrainer(Protocol):
    """What a backend offers: optimiser steps on ``-log q(u | x)`` and the log-density."""

    def run(self, indices: np.ndarray, rates: np.ndarray, decays: np.ndarray) -> None:
        """One step per row of ``indices`` ``[steps, batch]`` (rows of the training set),
        step ``t`` with step size ``rates[t]``; with ``settings.ema``, after each step the
        average moves to ``decays[t] * average + (1 - decays[t]) * weights``."""

    def validation_score(self) -> float:
        """Mean ``log q(u | x)`` over the validation set, with the current parameters (the
        average's with ``settings.ema``)."""

    def snapshot(self) -> Any:
        """A copy of the current parameters (the average's with ``settings.ema``), unaffected
        by later steps."""

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats (float64) under the parameters ``params``."""


@dataclass(frozen=True)
class FittedPosterior:
    """The best parameters found, the step they were found at, and the backend that scores."""

    trainer: PosteriorTrainer
    params: Any
    best_step: int
    steps: int  # steps taken (fewer than ``max_steps`` when it stopped early)
    best_score: float  # mean validation log q at ``best_step``

    def log_prob(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats."""
        return self.trainer.log_prob(self.params, x, u)


def initial_params(
    rng: np.random.Generator,
    features: int,
    skill_dim: int,
    image_shape: tuple[int, int, int] | None,
    settings: FitSettings = DEFAULT,
) -> dict[str, Layers]:
    """``{"head": MLP layers}`` plus ``"encoder"`` for images, as float32 ``(W, b)``.

    Dense weights (and 1x1 convolutions) are ``[in, out]``, 3x3 kernels ``[3, 3, in, out]``.
    """
    params = {"head": _uniform_layers(rng, (features, *settings.hidden, 2 * skill_dim))}
    if image_shape is not None:
        channels = (image_shape[2], *settings.encoder_channels)
        kernels = settings.encoder_kernels if settings.encoder == "keypoints" else ()
        params["encoder"] = [
            _uniform_layers(rng, pair, (3, 3) if kernels and kernels[index] == 3 else ())[0]
            for index, pair in enumerate(zip(channels[:-1], channels[1:]))
        ]
    return params


def head_features(
    x_dim: int, image_shape: tuple[int, int, int] | None, settings: FitSettings = DEFAULT
) -> int:
    """Width of the MLP's input: the flat observation, or the encoder's features per image
    (``2 x C`` coordinates for ``pointwise``; ``3 x C`` coordinates and peaks for ``keypoints``)."""
    if image_shape is None:
        return x_dim
    per_map = 3 if settings.encoder == "keypoints" else 2
    return per_map * settings.encoder_channels[-1]


def fit(
    make_trainer: Any,
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    seed: int,
    settings: FitSettings,
    image_shape: tuple[int, int, int] | None = None,
    progress: FitProgress | None = None,
) -> FittedPosterior:
    """Fit ``q(u | x)`` on ``train`` ``(x, u)`` and keep the parameters best on ``valid``.

    ``make_trainer(params, train, valid, image_shape, settings)`` is the backend's trainer
    factory. The fit stops at ``settings.max_steps``, or earlier at the first check at or after
    ``min_steps`` that ends ``patience`` checks in a row without a better validation score.
    """
    image_shape = tuple(image_shape) if image_shape is not None else None
    rng = np.random.default_rng([STREAM_TAG, seed])
    features = head_features(train[0].shape[1], image_shape, settings)
    params = initial_params(rng, features, train[1].shape[1], image_shape, settings)
    trainer = make_trainer(params, train, valid, image_shape, settings)
    rates = learning_rates(settings.max_steps, settings)
    decays = ema_decays(settings.max_steps, settings)
    best, best_score, best_step, done, stale = trainer.snapshot(), -math.inf, 0, 0, 0
    for chunk in chunks(settings.max_steps, settings.eval_every):
        indices = rng.integers(0, len(train[0]), size=(chunk, settings.batch), dtype=np.int32)
        trainer.run(indices, rates[done : done + chunk], decays[done : done + chunk])
        done += chunk
        score = trainer.validation_score()
        if score > best_score:
            best, best_score, best_step, stale = trainer.snapshot(), score, done, 0
        else:
            stale += 1
        if progress is not None:
            progress(done, settings.max_steps, best_score)
        if should_stop(done, stale, settings):
            break
    return FittedPosterior(trainer, best, best_step, done, float(best_score))


def should_stop(done: int, stale: int, settings: FitSettings) -> bool:
    """Whether a fit that has taken ``done`` steps, the last ``stale`` checks without a better
    validation score, stops before its ``max_steps``."""
    return settings.patience > 0 and done >= settings.min_steps and stale >= settings.patience


def learning_rates(steps: int, settings: FitSettings = DEFAULT) -> np.ndarray:
    """The step size per step: after ``settings.warmup`` steps rising linearly to it, the
    learning rate cosine-decayed over the rest of ``steps`` to its final fraction."""
    warmup = min(settings.warmup, steps)
    rise = np.arange(1, warmup + 1, dtype=np.float64) / max(warmup, 1)
    t = np.arange(steps - warmup, dtype=np.float64) / max(steps - warmup, 1)
    final = settings.final_fraction
    shape = final + (1.0 - final) * 0.5 * (1.0 + np.cos(np.pi * t))
    return (settings.learning_rate * np.concatenate([rise, shape])).astype(np.float32)


def ema_decays(steps: int, settings: FitSettings = DEFAULT) -> np.ndarray:
    """The weight average's decay per step: ``min(ema, (1 + t) / (10 + t))`` at step ``t``, so
    that the first steps' average forgets the initial weights quickly; zeros without ``ema``."""
    if settings.ema <= 0.0:
        return np.zeros(steps, dtype=np.float32)
    t = np.arange(steps, dtype=np.float64)
    return np.minimum(settings.ema, (1.0 + t) / (10.0 + t)).astype(np.float32)


def chunks(steps: int, every: int) -> list[int]:
    """``steps`` cut into runs of ``every`` (the validation checks), the remainder last."""
    return [every] * (steps // every) + ([steps % every] if steps % every else [])


def _uniform_layers(
    rng: np.random.Generator, sizes: tuple[int, ...], kernel: tuple[int, ...] = ()
) -> Layers:
    layers = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(n_in * math.prod(kernel))
        weight = rng.uniform(-bound, bound, (*kernel, n_in, n_out)).astype(np.float32)
        bias = rng.uniform(-bound, bound, (n_out,)).astype(np.float32)
        layers.append((weight, bias))
    return layers
