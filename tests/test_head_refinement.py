"""An image fit's second phase: the head refined on the frozen encoder's features.

The image default descends encoder and head together, then freezes the encoder at the kept
parameters, encodes every image once and trains the MLP head alone (``head_steps``), keeping the
best on validation from the first phase's kept parameters on (``docs/evaluation.md``).
"""

from __future__ import annotations

import numpy as np
import pytest

from opeb_cli import evaluation, posterior_fit

SHAPE = (13, 13, 3)


class ScriptedImageTrainer:
    """A trainer with given validation scores that records what each phase was handed."""

    made: list[ScriptedImageTrainer] = []

    def __init__(self, params, train, valid, image_shape, settings, scores) -> None:
        self.params, self.image_shape, self.settings = params, image_shape, settings
        self.train_x = train[0]
        self.scores = scores
        self.steps = 0
        ScriptedImageTrainer.made.append(self)

    def run(self, indices, rates, decays, truncation) -> None:
        self.steps += len(indices)
        self.truncation = truncation

    def validation_score(self) -> float:
        return self.scores.pop(0)

    def snapshot(self):
        return ("phase", len(ScriptedImageTrainer.made), self.steps)

    def log_prob(self, params, x, u):
        return np.full(len(x), float(x[0, 0]))

    def features(self, params, x):
        return np.full((len(x), 7), 2.0, np.float32)

    def head_layers(self, params):
        return [(np.zeros((7, 4), np.float32), np.zeros(4, np.float32))]


def scripted(scores: list[float], **changes) -> posterior_fit.FittedPosterior:
    ScriptedImageTrainer.made = []
    settings = posterior_fit.DEFAULT_IMAGES.replace(
        max_steps=40, min_steps=40, eval_every=10, **changes
    )
    x = np.zeros((30, int(np.prod(SHAPE))), np.float32)
    u = np.zeros((30, 2), np.float32)

    def make(*args):
        return ScriptedImageTrainer(*args, scores=scores)

    return posterior_fit.fit(make, (x, u), (x, u), 0, settings, SHAPE)


def test_the_head_phase_starts_from_the_kept_parameters_and_keeps_its_best() -> None:
    # phase 1: checks 1, 3 (kept at 20), 2, 2; phase 2 starts at 3 (its own first score), then
    # 2.5, 4 (kept: step 40 + 20), 3.5
    fitted = scripted([1.0, 3.0, 2.0, 2.0, 3.0, 2.5, 4.0, 3.5], head_steps=30)
    encoder, head = ScriptedImageTrainer.made
    assert head.image_shape is None and head.settings.max_steps == 30
    assert head.settings.batch == posterior_fit.DEFAULT_IMAGES.head_batch
    assert head.settings.learning_rate == posterior_fit.DEFAULT_IMAGES.head_learning_rate
    assert list(head.params) == ["head"] and head.params["head"][0][0].shape == (7, 4)
    assert head.train_x.shape == (30, 7)  # the encoder's features, not the images
    assert np.all(head.truncation == 1.0)  # the truncated loss throughout the head phase
    assert (fitted.steps, fitted.best_step, fitted.best_score) == (70, 60, 4.0)
    assert fitted.params == ("phase", 2, 20)
    # scoring goes through the frozen encoder, then the head
    assert fitted.log_prob(np.zeros((3, 507), np.float32), np.zeros((3, 2))).tolist() == [2.0] * 3


def test_a_head_phase_that_finds_nothing_better_keeps_the_first_phase() -> None:
    fitted = scripted([1.0, 3.0, 2.0, 2.0, 3.0, 1.0, 1.0, 1.0], head_steps=30)
    assert (fitted.steps, fitted.best_step, fitted.best_score) == (70, 20, 3.0)
    assert fitted.params == ("phase", 2, 0)  # the head trainer's start: the kept head


def test_flat_observations_have_no_head_phase() -> None:
    ScriptedImageTrainer.made = []
    settings = posterior_fit.DEFAULT.replace(max_steps=20, min_steps=20, eval_every=10,
                                             head_steps=50)  # fmt: skip
    data = (np.zeros((30, 2), np.float32), np.zeros((30, 2), np.float32))
    fitted = posterior_fit.fit(
        lambda *a: ScriptedImageTrainer(*a, scores=[1.0, 2.0]), data, data, 0, settings
    )
    assert fitted.steps == 20 and len(ScriptedImageTrainer.made) == 1


def bright_pixel_images(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Skills in [-1/2, 1/2]^2 and a dim background with one bright pixel at the skill's place."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
    images = rng.uniform(0.0, 0.2, (n, *SHAPE)).astype(np.float32)
    cells = np.clip(((z + 0.5) * SHAPE[0]).astype(int), 0, SHAPE[0] - 1)
    images[np.arange(n), cells[:, 1], cells[:, 0], :] = 1.0
    return z, images.reshape(n, -1)


@pytest.mark.parametrize("backend", ["jax", pytest.param("torch", marks=pytest.mark.long)])
def test_refining_the_head_raises_a_short_image_fit(backend: str) -> None:
    z, images = bright_pixel_images(2_000, seed=3)
    # 60 steps leave the head far from its best on the encoder they reach (measured: JAX 3.16
    # nats, 4.53 after the head phase; both encoders, the image fit before the maps' moments,
    # whose pointwise encoder alone places the pixel well enough in 60 steps: 3.37, 3.27 after)
    short = posterior_fit.MAPS_IMAGES.replace(
        max_steps=60, min_steps=60, eval_every=20, head_steps=0
    )
    results = [
        evaluation.score_samples(z, images, 1.0, 2, seed=1, fit=fit, image_shape=SHAPE,
                                 backend=backend)  # fmt: skip
        for fit in (short, short.replace(head_steps=300))
    ]
    alone, refined = results
    assert refined.fit_steps == 360 and alone.fit_steps == 60
    # the refined head reads clearly more on the held-out split than the first phase alone
    assert refined.nats > alone.nats + 0.5, (alone.nats, refined.nats)
