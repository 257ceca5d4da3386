"""The evaluation posterior's fit, framework-neutral: settings, initial weights, minibatches, best.

:mod:`opeb_cli.evaluation` owns the protocol (samples, split, standardisation, nats). This module
owns everything of the posterior fit that is the same whatever framework runs it:

- its settings (:class:`FitSettings`): the network, the posterior's family, the optimiser's
  schedule, the batch, how often the validation split is scored and when the fit stops. The
  named ones are in :data:`FITS` (flat observations) and :data:`IMAGE_FITS` (images):
  ``default``, ``legacy`` (the fixed 8,000-step Gaussian fit behind the project's earlier
  numbers, kept so that ``benchmarks/eval_speed.py`` can measure both side by side) and
  ``short`` (the fast Gaussian fit that was the default before); flat observations also have
  ``polyak`` (the default's Gaussian: the weights' moving average, :data:`POLYAK`), images
  ``long``, ``pixels`` and ``plain`` (earlier image defaults, :data:`IMAGE_FITS`);
- the network: a ReLU MLP ending in a Gaussian head (mean, log std), after, for image
  observations, an encoder: ``pointwise`` (the legacy 1x1 ReLU convolutions and a spatial
  soft-argmax, :func:`backends.core.pixel_encoder_apply`), ``keypoints`` (3x3 and 1x1
  convolutions whose last maps each give a soft-argmax position and a peak value,
  :func:`backends.core.keypoint_encoder_apply`) or ``both`` side by side (the image default),
  whose first layers (``image_statistics``) may also read each image standardised by its own
  pixels (:func:`backends.core.with_image_statistics`; the image default does), and whose input
  may also hold each pixel's blend maps (``blend_maps``, :mod:`opeb_cli.blend_maps`: how much of
  a pure colour blended over one of its image's own most frequent colours makes it, computed
  by :mod:`opeb_cli.evaluation` before the fit; the image default reads them), and whose MLP
  may also read each lit map's mass and centroid (``blend_moments``,
  :func:`opeb_cli.blend_maps.map_moments`: columns after the image, which
  :func:`backends.core.posterior_features` hands the head as they are; the image default does);
- the posterior's family (``head``): a diagonal Gaussian, or (the default) the same Gaussian
  truncated to the cube ``[-1/2, 1/2]^d`` that ``u = z / l`` fills
  (:func:`backends.core.truncated_gaussian_log_prob`): a valid density on the skills' known
  support, so it is still a lower bound on ``I(Z; S_n)``, and a tighter one: for the same outputs
  its log-density is never lower, and it can be the uniform density where an observation says
  nothing of a skill coordinate (a Gaussian then loses 0.18 nats per coordinate);
- its initial weights and biases, uniform in ``+-1/sqrt(fan_in)``, and every minibatch's indices
  (drawn with replacement), all from one NumPy generator seeded by the evaluation seed;
- the loop: AdamW steps (weight decay 0 is Adam) with a step size that optionally rises linearly
  for ``warmup`` steps and is then cosine-decayed, in chunks of ``eval_every`` steps, keeping the
  parameters with the best mean validation log-likelihood, and stopping once ``patience`` checks
  in a row (after ``min_steps``) found nothing better; for images, optionally a second phase
  (``head_steps``, :func:`refine_head`) that trains the MLP head alone on the features of the
  encoder frozen at the kept parameters;
- optionally (``uniform_mix`` > 0) the posterior scored as each coordinate's mixture with the
  uniform density on the box, its weight chosen on the validation split
  (:func:`choose_uniform_weight`; the image default does);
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

MAX_PALETTE = 8  # the most palette colours a fit's blend maps may read against
UNIFORM_CANDIDATES = 4  # the weights of a uniform mixture tried besides 0 (uniform_mix)

STREAM_TAG = 0x0E7A2  # the posterior fit's NumPy stream, apart from the protocol's sampling

Layers = list[tuple[np.ndarray, np.ndarray]]
# progress(steps done, steps at most, best validation score so far): called after every check
FitProgress = Callable[[int, int, float], None]


@dataclass(frozen=True)
class FitSettings:
    """Everything that decides a posterior fit, besides the data and the seed."""

    name: str
    hidden: tuple[int, ...]
    # used only for image observations; ``both`` reads the image through a pointwise encoder of
    # POINTWISE_CHANNELS and a keypoint one of encoder_channels side by side
    encoder: Literal["pointwise", "keypoints", "both"]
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
    # the posterior's family: a diagonal Gaussian, or the same Gaussian truncated to the skill
    # cube (renormalised there; never a lower log-density for the same outputs)
    head: Literal["gaussian", "truncated"] = "gaussian"
    # with the truncated head, this fraction of ``max_steps`` first descends the plain Gaussian's
    # loss (the same outputs); validation, keeping and scoring use the truncated density always
    gaussian_start: float = 0.0
    # images only: after the fit above, the encoder is frozen at the kept parameters, every
    # image is encoded once, and the MLP alone takes this many more steps on those features
    # (its own cosine schedule from ``head_learning_rate``, minibatches of ``head_batch``, the
    # truncated loss, checks every ``eval_every``), keeping the best on validation from the
    # kept parameters on; 0: no such phase. A head step costs about a fifth of a full one.
    head_steps: int = 0
    head_learning_rate: float = 4e-3
    head_batch: int = 128
    # the head phase's own moving average of the weights (as ``ema``; 0: none)
    head_ema: float = 0.0
    # the head phase's steps of linear warm-up from a zero step size (its Adam state starts
    # afresh, so its first steps at the peak size can throw the head off its kept weights)
    head_warmup: int = 0
    # the head phase's own decoupled weight decay (as ``weight_decay``)
    head_weight_decay: float = 1e-4
    # images only: each encoder map, before its soft-argmax and peak, is multiplied by a learned
    # factor exp(s), s starting at log(map_scale), so Adam sharpens a map by factors; 0: none
    map_scale: float = 0.0
    # images only: 1, the encoders' first layers also read each image standardised by its own
    # pixels' mean and std per channel (instance normalisation), beside the pixels as they are;
    # 2, every encoder layer reads its input maps so as well; 0: neither
    image_statistics: int = 0
    # images only: every pixel also read as each pure colour blended over one of its image's
    # this many most frequent colours (:mod:`opeb_cli.blend_maps`), extra channels beside the
    # pixels; 0: none
    blend_maps: int = 0
    # images with blend maps only: 1, the MLP head also reads each lit map's mass and linear
    # centroid (:func:`opeb_cli.blend_maps.map_moments`) beside the encoders' features; 0: not
    blend_moments: int = 0
    # above 0: after the fit, each coordinate's posterior becomes the mixture (1 - w) q + w U of
    # itself and the uniform density U on the skills' box, the weight w chosen on the
    # validation split among 0 and uniform_mix x 10^-k, k < UNIFORM_CANDIDATES
    # (:func:`choose_uniform_weight`): a valid density still, whose log is never below log w
    # where the fitted posterior is sure and wrong; 0: the posterior as fitted
    uniform_mix: float = 0.0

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
# The fast Gaussian fit that was the default before the truncated head (and served the quick
# checks during training): 0.09 to 0.16 nats below `legacy` on four of six checkpoints.
SHORT = FitSettings(
    name="short",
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
SHORT_IMAGES = SHORT.replace(name="short", learning_rate=4e-3, max_steps=5000, min_steps=3800)
# Flat observations only: the short fit's network with the weights' moving average (ema) scored
# in their place, minibatches of 64 and checks every 200 steps; a Gaussian. It read 0.005 nats
# below `legacy` on a four-rooms checkpoint but 0.033 and 0.072 below on a four-rooms-pick-place
# one (docs/evaluation.md).
POLYAK = SHORT.replace(
    name="polyak", ema=0.999, batch=64, max_steps=6000, min_steps=4500, eval_every=200
)
# The default, flat observations: `polyak` with the Gaussian truncated to the skill cube, whose
# first half descends the plain Gaussian's loss (from the start, the truncated loss can settle
# with means far outside the cube; measured on an image task). The truncation is a tighter
# family, not a looser fit (docs/evaluation.md).
DEFAULT = POLYAK.replace(
    name="default", head="truncated", gaussian_start=0.5, max_steps=5000, min_steps=3800
)
# The image fit before the maps' moments (`maps`): the truncated head as for flat observations,
# reading each image through the pointwise encoder and a keypoint one (a 3x3 convolution, two
# 1x1; each last map's soft-argmax position and peak) side by side: either alone read lower on
# one of the two image tasks. Both encoders also read each image standardised by its own pixels
# (image_statistics), which read 0.1 to 0.4 nats more on qr-nav checkpoints and 0.9 to 1.2 on a
# qr-pick-place one, and every pixel as pure colours blended over one of its image's two most
# frequent colours (blend_maps: opeb_cli.blend_maps), which read 1.5 nats more over five qr-nav
# seeds and 4.1 more over five qr-pick-place ones. 2,000 steps of 128 at 6e-3 (0.06 to 0.46 nats
# more than 4e-3 on four checkpoints with the maps), validated every 250, then 4,000 steps of the
# head alone on the frozen encoders' features (about a fifth of a full step each; 0.11 and 0.26
# nats more when measured). Each map's learned scale, starting at 4, read 0.17 more on average
# over five qr-pick-place checkpoints (-0.27 to +0.67 each) and 0.06 more on a qr-nav one.
MAPS_IMAGES = SHORT_IMAGES.replace(
    name="maps",
    head="truncated",
    gaussian_start=0.5,
    encoder="both",
    encoder_channels=(16, 16, 16),
    encoder_kernels=(3, 1, 1),
    learning_rate=6e-3,
    max_steps=2000,
    min_steps=1500,
    eval_every=250,
    head_steps=4000,
    map_scale=4.0,
    image_statistics=1,
    blend_maps=2,
)
# The default, images: `maps` whose head also reads each lit map's mass and linear centroid
# (blend_moments: a sprite's exact position), through the pointwise encoder alone (three 1x1
# layers of encoder_channels; the keypoint one's 3x3 layer is what cost the time): 0.09 to 0.21
# nats more than `maps` over five qr-nav seeds and 0.37 to 0.65 over five qr-pick-place ones,
# in about 0.6 of its time. Scored as a mixture with the uniform density (uniform_mix: a
# posterior sure and wrong on a rare image read one held-out sample at -413 nats). 1,500 joint
# steps, then 16,000 head steps whose weights decay by 0.02 (head_weight_decay): without the
# decay a head phase that long overfits on some fits (its validation score peaking early), so
# one qr-pick-place checkpoint read 14.68 to 15.00 by the fit's seed; with it, 0.22 and 0.11
# nats above the default before (2,000 joint and 8,000 undecayed head steps) on two
# qr-pick-place checkpoints and the same on a qr-nav one, each a mean over fit seeds, and twice
# the head steps, 3.3 times the joint steps or a 3 x 384 MLP read no higher (a decay of 0.05
# read 0.04 lower on all three, 0.2 far lower). The default before is
# `default:max_steps=2000,min_steps=1500,head_steps=8000,head_weight_decay=0.0001`.
# docs/evaluation.md, "The maps' moments" and "Is it converged?".
DEFAULT_IMAGES = MAPS_IMAGES.replace(
    name="default",
    encoder="pointwise",
    blend_moments=1,
    uniform_mix=0.01,
    max_steps=1500,
    min_steps=1100,
    head_steps=16000,
    head_weight_decay=0.02,
)
# the image default before the blend maps, whose encoders learn to read the pixels alone
PIXELS_IMAGES = MAPS_IMAGES.replace(name="pixels", blend_maps=0, learning_rate=4e-3)
# the image default before each image's statistics (and with 3,000 joint steps): the fit of
# the figures of earlier versions, kept so that they can be reproduced and compared
PLAIN_IMAGES = PIXELS_IMAGES.replace(
    name="plain", image_statistics=0, max_steps=3000, min_steps=2300
)
# the image default with 5,000 joint steps checked every 100 (then the same head phase)
LONG_IMAGES = DEFAULT_IMAGES.replace(name="long", max_steps=5000, min_steps=3800, eval_every=100)
FITS = {"default": DEFAULT, "legacy": LEGACY, "polyak": POLYAK, "short": SHORT}
IMAGE_FITS = {
    "default": DEFAULT_IMAGES, "legacy": LEGACY, "long": LONG_IMAGES, "maps": MAPS_IMAGES,
    "pixels": PIXELS_IMAGES, "plain": PLAIN_IMAGES, "short": SHORT_IMAGES,
}


class UnknownFitError(ValueError):
    """A fit name that :data:`FITS` does not hold."""


def get_fit(fit: str | FitSettings, images: bool = False) -> FitSettings:
    """The settings named ``fit`` for flat (or, with ``images``, image) observations, or ``fit``
    itself when it already is settings.

    ``NAME:key=value,...`` changes settings of the named fit (``default:max_steps=10000``;
    tuples as ``256/256/256``); the result carries the whole text as its name, so ``eval.json``
    says what ran. An unknown name or key, or a value of the wrong kind, is an
    :class:`UnknownFitError`.
    """
    if isinstance(fit, FitSettings):
        return fit
    name, _, overrides = fit.partition(":")
    fits = IMAGE_FITS if images else FITS
    try:
        settings = fits[name]
    except KeyError:
        kind = "image observations" if images else "flat observations"
        raise UnknownFitError(
            f"unknown fit {name!r} for {kind}; choose one of: {', '.join(fits)}"
        ) from None
    changes = dict(_override(settings, item) for item in overrides.split(",") if item)
    if not changes:
        return settings
    settings = settings.replace(**changes, name=fit)
    kernels = settings.encoder_kernels if settings.encoder != "pointwise" else ()
    if kernels and (len(kernels) != len(settings.encoder_channels) or set(kernels) - {1, 3}):
        raise UnknownFitError(
            f"fit {fit!r}: encoder_kernels must be 1 or 3, one per layer of encoder_channels"
        )
    return settings


_CHOICES = {
    "encoder": ("pointwise", "keypoints", "both"),
    "activation": ("relu", "silu"),
    "head": ("gaussian", "truncated"),
}


def _override(settings: FitSettings, item: str) -> tuple[str, Any]:
    """One ``key=value`` of a fit's text, checked against the setting it replaces."""
    key, _, text = item.partition("=")
    fields = [field.name for field in dataclasses.fields(FitSettings) if field.name != "name"]
    if key not in fields:
        raise UnknownFitError(f"unknown fit setting {key!r}; choose from: {', '.join(fields)}")
    current = getattr(settings, key)
    try:
        if isinstance(current, tuple):
            value: Any = tuple(int(part) for part in text.split("/"))
            ok = all(part > 0 for part in value)
        elif isinstance(current, str):
            value, ok = text, text in _CHOICES.get(key, (text,))
        elif isinstance(current, int):
            value = int(text)
            zero = (
                "patience", "warmup", "head_steps", "head_warmup", "image_statistics",
                "blend_maps", "blend_moments",
            )
            top = {"image_statistics": 2, "blend_maps": MAX_PALETTE, "blend_moments": 1}.get(
                key, value
            )
            ok = (0 if key in zero else 1) <= value <= top
        else:
            value = float(text)
            # fractions of a schedule or a moving average's decay: at most 1 (the decay below 1)
            top = {
                "gaussian_start": 1.0, "final_fraction": 1.0, "ema": 0.999999, "head_ema": 0.999999,
                "uniform_mix": 0.5,
            }.get(key, math.inf)
            ok = math.isfinite(value) and 0.0 <= value <= top
    except ValueError:
        ok = False
    if not ok:
        raise UnknownFitError(f"bad value {text!r} for fit setting {key!r}")
    return key, value


class PosteriorTrainer(Protocol):
    """What a backend offers: optimiser steps on ``-log q(u | x)`` and the log-density."""

    def run(
        self, indices: np.ndarray, rates: np.ndarray, decays: np.ndarray, truncation: np.ndarray
    ) -> None:
        """One step per row of ``indices`` ``[steps, batch]`` (rows of the training set),
        step ``t`` with step size ``rates[t]``, down ``-log q`` whose truncation term (the
        truncated head's log mass in the box) has the weight ``truncation[t]`` (0: the plain
        Gaussian's loss); with ``settings.ema``, after each step the average moves to
        ``decays[t] * average + (1 - decays[t]) * weights``."""

    def validation_score(self) -> float:
        """Mean ``log q(u | x)`` over the validation set, with the current parameters (the
        average's with ``settings.ema``)."""

    def snapshot(self) -> Any:
        """A copy of the current parameters (the average's with ``settings.ema``), unaffected
        by later steps."""

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats (float64) under the parameters ``params``."""

    def log_prob_terms(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per sample and skill coordinate ``[n, d]``, the terms whose sum is ``log q(u | x)``
        (the posterior is diagonal), float64."""

    def features(self, params: Any, x: np.ndarray) -> np.ndarray:
        """Images only: the encoder's output under ``params`` for the rows of ``x`` (at most
        :data:`ENCODE_CHUNK` of them), float32 ``[rows, features]``, what the MLP head reads."""

    def head_layers(self, params: Any) -> Layers:
        """The MLP head's layers of ``params`` as float32 NumPy ``(W, b)``."""


class Scorer(Protocol):
    """What scores the held-out split: ``log q(u | x)`` under given parameters."""

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats (float64) under the parameters ``params``."""

    def log_prob_terms(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per sample and skill coordinate ``[n, d]``, the terms whose sum is ``log q(u | x)``
        (the posterior is diagonal), float64."""


# The posterior models u = z / l, so each coordinate lies in [-1/2, 1/2]: the truncated head's box.
SKILL_HALF_WIDTH = 0.5
# Images encoded per call when the head is refined on a frozen encoder (:func:`refine_head`),
# and held-out samples scored per call: one array shape for JAX to compile.
ENCODE_CHUNK = 5000
# Images the encoder holds at once within a call (validation, encoding, scoring): 40,000
# qr-pick-place images encode about 2.6 times faster in blocks of 500 than of 5,000 on a 2-core
# CPU (JAX), each block's maps staying in the cache.
ENCODE_BLOCK = 500
# The pointwise branch of the ``both`` encoder: the legacy encoder's channels.
POINTWISE_CHANNELS = (16, 16)
# The truncated head's starting log std: that of the uniform distribution on [-1/2, 1/2].
TRUNCATED_START_LOG_STD = math.log(1.0 / math.sqrt(12.0))


@dataclass(frozen=True)
class FittedPosterior:
    """The best parameters found, the step they were found at, and the backend that scores."""

    trainer: Scorer
    params: Any
    best_step: int
    steps: int  # steps taken (fewer than ``max_steps`` when it stopped early)
    best_score: float  # mean validation log q at ``best_step``

    def log_prob(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats."""
        return self.trainer.log_prob(self.params, x, u)

    def log_prob_terms(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per sample and skill coordinate, the terms of ``log q(u | x)`` (``[n, d]``)."""
        return self.trainer.log_prob_terms(self.params, x, u)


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
    if settings.head == "truncated":
        # A truncated Gaussian as wide as the default start (std about 1) is nearly flat over the
        # box, so its log-density barely moves with the outputs and the fit starts on a plateau
        # (measured: docs/evaluation.md). It starts instead at the std of the uniform skill.
        log_std_bias = params["head"][-1][1][skill_dim:]
        log_std_bias += np.float32(TRUNCATED_START_LOG_STD)
    statistics = settings.image_statistics
    if image_shape is not None and settings.encoder == "both":
        params["encoder"] = _encoder_layers(
            rng, image_shape[2], POINTWISE_CHANNELS, (), statistics
        )
        params["keypoints"] = _encoder_layers(
            rng, image_shape[2], settings.encoder_channels, settings.encoder_kernels, statistics
        )
    elif image_shape is not None:
        kernels = settings.encoder_kernels if settings.encoder == "keypoints" else ()
        params["encoder"] = _encoder_layers(
            rng, image_shape[2], settings.encoder_channels, kernels, statistics
        )
    if image_shape is not None and settings.map_scale > 0.0:
        params["map_scales"] = [_map_scales(params, settings.map_scale)]
    return params


def _map_scales(params: dict[str, Layers], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The per-map log scales of :func:`backends.core.scale_maps`, all ``log(scale)``: the
    first encoder's, then the keypoint encoder's (of ``both``; a single encoder's pair holds
    an unused copy of the first, so every entry of ``params`` stays a list of pairs)."""
    first = np.full(params["encoder"][-1][1].shape, math.log(scale), np.float32)
    second = params["keypoints"][-1][1] if "keypoints" in params else first
    return first, np.full(second.shape, math.log(scale), np.float32)


def _encoder_layers(
    rng: np.random.Generator,
    in_channels: int,
    channels: tuple[int, ...],
    kernels: tuple[int, ...],
    statistics: int = 0,
) -> Layers:
    """Convolution layers: 1x1 (``[in, out]``) unless ``kernels`` says 3 (``[3, 3, in, out]``).

    A layer that also reads its input's image statistics (``statistics`` 1: the first; 2: every
    one; :func:`backends.core.with_image_statistics`) has twice its input channels."""
    sizes = (in_channels, *channels)
    return [
        _uniform_layers(
            rng,
            (n_in * (2 if statistics >= (1 if index == 0 else 2) else 1), n_out),
            (3, 3) if kernels and kernels[index] == 3 else (),
        )[0]
        for index, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:]))
    ]


def head_features(
    x_dim: int, image_shape: tuple[int, int, int] | None, settings: FitSettings = DEFAULT
) -> int:
    """Width of the MLP's input: the flat observation, or the encoder's features per image
    (``2 x C`` coordinates for ``pointwise``; ``3 x C`` coordinates and peaks for ``keypoints``)
    and any columns of ``x`` after the image (the blend maps' moments), which it reads as they
    are (:func:`backends.core.posterior_features`)."""
    if image_shape is None:
        return x_dim
    extra = x_dim - math.prod(image_shape)  # columns after the image, read as they are
    if settings.encoder == "both":
        return 2 * POINTWISE_CHANNELS[-1] + 3 * settings.encoder_channels[-1] + extra
    per_map = 3 if settings.encoder == "keypoints" else 2
    return per_map * settings.encoder_channels[-1] + extra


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
    For images with ``settings.head_steps``, the head is then refined on the frozen encoder
    (:func:`refine_head`); the steps and the kept step count both phases' steps.
    """
    image_shape = tuple(image_shape) if image_shape is not None else None
    rng = np.random.default_rng([STREAM_TAG, seed])
    features = head_features(train[0].shape[1], image_shape, settings)
    params = initial_params(rng, features, train[1].shape[1], image_shape, settings)
    trainer = make_trainer(params, train, valid, image_shape, settings)
    head_steps = settings.head_steps if image_shape is not None else 0
    total = settings.max_steps + head_steps

    def report(done: int, best_score: float) -> None:
        if progress is not None:
            progress(done, total, best_score)

    best, best_step, done, best_score = _descend(
        trainer, rng, len(train[0]), settings, settings.max_steps, report
    )
    fitted = FittedPosterior(trainer, best, best_step, done, best_score)
    if head_steps == 0:
        return fitted
    return refine_head(make_trainer, trainer, fitted, train, valid, rng, settings, report)


def _descend(
    trainer: PosteriorTrainer,
    rng: np.random.Generator,
    rows: int,
    settings: FitSettings,
    steps: int,
    report: Callable[[int, float], None],
    start: tuple[Any, int, float] | None = None,
    offset: int = 0,
) -> tuple[Any, int, int, float]:
    """``steps`` steps of ``trainer`` in chunks of ``settings.eval_every``, each chunk's
    minibatches drawn from ``rng`` over ``rows`` training rows; after each chunk the validation
    check, keeping the best (from ``start``, ``(params, step, score)``, when given) and stopping
    early by :func:`should_stop`. Returns the kept parameters, their step, the steps taken and
    the kept score; steps are counted from ``offset``."""
    rates = learning_rates(steps, settings)
    decays = ema_decays(steps, settings)
    truncation = truncation_weights(steps, settings)
    best, best_step, best_score = start or (trainer.snapshot(), 0, -math.inf)
    done, stale = 0, 0
    for chunk in chunks(steps, settings.eval_every):
        indices = rng.integers(0, rows, size=(chunk, settings.batch), dtype=np.int32)
        taken = slice(done, done + chunk)
        trainer.run(indices, rates[taken], decays[taken], truncation[taken])
        done += chunk
        score = trainer.validation_score()
        if score > best_score:
            best, best_score, best_step, stale = trainer.snapshot(), score, offset + done, 0
        else:
            stale += 1
        report(offset + done, best_score)
        if should_stop(done, stale, settings):
            break
    return best, best_step, offset + done, float(best_score)


def head_settings(settings: FitSettings) -> FitSettings:
    """The settings of :func:`refine_head`'s phase: the head's own step size, minibatch and
    ``head_steps`` (all taken), its warm-up (``head_warmup``) and weight decay
    (``head_weight_decay``), the truncated (or Gaussian) loss throughout, the weights' average
    of ``head_ema``."""
    return settings.replace(
        name=settings.name,
        learning_rate=settings.head_learning_rate,
        batch=settings.head_batch,
        max_steps=settings.head_steps,
        min_steps=settings.head_steps,
        warmup=settings.head_warmup,
        weight_decay=settings.head_weight_decay,
        ema=settings.head_ema,
        gaussian_start=0.0,
        head_steps=0,
    )


def encode(trainer: PosteriorTrainer, params: Any, x: np.ndarray) -> np.ndarray:
    """Every row of ``x`` through the encoder of ``params``, :data:`ENCODE_CHUNK` at a time."""
    parts = [
        trainer.features(params, x[start : start + ENCODE_CHUNK])
        for start in range(0, len(x), ENCODE_CHUNK)
    ]
    return np.concatenate(parts).astype(np.float32)


def refine_head(
    make_trainer: Any,
    encoder: PosteriorTrainer,
    fitted: FittedPosterior,
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
    settings: FitSettings,
    report: Callable[[int, float], None],
) -> FittedPosterior:
    """The image fit's second phase: the encoder frozen at ``fitted``'s kept parameters, every
    training and validation image encoded once, and the MLP head alone descending from its kept
    weights for ``settings.head_steps`` steps on those features (a head step costs a fraction
    of a full one, so many more fit in the same time). The best on validation is kept, starting
    from the kept parameters themselves, so it never scores them lower on validation. The
    result scores an image through the frozen encoder, then the refined head. ``encoder`` is
    the first phase's trainer."""
    encoded = (encode(encoder, fitted.params, train[0]), encode(encoder, fitted.params, valid[0]))
    phase = head_settings(settings)
    head = make_trainer(
        {"head": encoder.head_layers(fitted.params)}, (encoded[0], train[1]),
        (encoded[1], valid[1]), None, phase,
    )
    start = (head.snapshot(), fitted.best_step, head.validation_score())
    best, best_step, done, best_score = _descend(
        head, rng, len(train[0]), phase, phase.max_steps, report, start, fitted.steps
    )
    scorer = FrozenEncoder(encoder, fitted.params, head)
    return FittedPosterior(scorer, best, best_step, done, best_score)


class FrozenEncoder:
    """``log q(u | x)`` of an image posterior whose head was refined on its frozen encoder:
    the encoder's features under the first phase's kept parameters, then the head's density."""

    def __init__(self, encoder: PosteriorTrainer, encoder_params: Any, head: PosteriorTrainer):
        self._encoder = encoder
        self._encoder_params = encoder_params
        self._head = head

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._head.log_prob(params, encode(self._encoder, self._encoder_params, x), u)

    def log_prob_terms(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        features = encode(self._encoder, self._encoder_params, x)
        return self._head.log_prob_terms(params, features, u)


def uniform_candidates(largest: float) -> list[float]:
    """The weights :func:`choose_uniform_weight` tries: 0, then ``largest`` and its tenths down
    to ``largest x 10^-(UNIFORM_CANDIDATES - 1)``; only 0 when ``largest`` is 0."""
    if largest <= 0.0:
        return [0.0]
    return [0.0, *(largest * 10.0**-k for k in range(UNIFORM_CANDIDATES))]


def mix_uniform(terms: np.ndarray, weight: float) -> np.ndarray:
    """Per sample and coordinate ``[n, d]``, the log-density terms of ``(1 - w) q + w U`` from
    those of ``q`` (``log q(u_i | x)``); ``U`` is the uniform density on ``[-1/2, 1/2]``, 1 there.
    A mixture of two densities is a density, so the bound stays a bound."""
    if weight <= 0.0:
        return terms
    return np.logaddexp(math.log1p(-weight) + terms, math.log(weight))


def choose_uniform_weight(valid_terms: np.ndarray, largest: float) -> float:
    """The weight of :func:`uniform_candidates` whose mixture has the best mean validation
    log-likelihood (the first of equals, so 0 when mixing gains nothing)."""
    candidates = uniform_candidates(largest)
    scores = [float(np.mean(np.sum(mix_uniform(valid_terms, w), axis=1))) for w in candidates]
    return candidates[int(np.argmax(scores))]


def truncation_weights(steps: int, settings: FitSettings = DEFAULT) -> np.ndarray:
    """Per step, the weight of the truncated head's log mass in the loss: 0 for the first
    ``gaussian_start`` of the steps (the plain Gaussian's loss), then 1; all 0 for a Gaussian
    head. A per-step input, so one compiled scan serves both phases."""
    if settings.head == "gaussian":
        return np.zeros(steps, dtype=np.float32)
    first = int(round(settings.gaussian_start * steps))
    return (np.arange(steps) >= first).astype(np.float32)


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
