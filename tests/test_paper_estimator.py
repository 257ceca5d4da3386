"""The ``paper`` estimator (appendices C and D) learns, points the right way and moves ``l`` right.

Each test can fail: (a) on a frozen mid-training state the critics' gradient in ``theta`` has a
mean cosine of at least 0.3 with the autodiff gradient of the same reward (each copy's own reward
in its own parameter); (c) a short run gains at least 1.5 nats over its untrained skillset. The
training of (a) and (c) is one module-scoped run, compiled once. (b), the outer bandit on a
channel whose information is known, is in ``test_paper_outer_bandit.py`` (a file of its own, so
the two halves run on the two test workers side by side).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jax")

import jax  # noqa: E402

from backends.jax.learner import Learner  # noqa: E402
from opeb_cli import evaluation  # noqa: E402
from opeb_cli.checkpoint import Checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

TRAIN_UPDATES = 100

FOUR_ROOMS = {
    "env": "four-rooms",
    "estimator": "paper",
    "budget": {"updates": TRAIN_UPDATES},
    "interaction": {"skills_per_phase": 64, "replay_capacity": 2048},
    "policy": {"hidden": [4], "lr": 3.0e-3},
    "reward": {"inner_steps": 10, "batch": 64, "hidden": [32, 32], "kl_critics": 1},
    "paper": {"inner_steps": 10, "batch": 32, "copy_lr": 2.0e-3},
    "logging": {"quick_eval_samples": 2000},
}


def quick_nats(learner: Learner) -> float:
    """The evaluation protocol on 6,000 fresh skills with a shorter posterior fit."""
    meta = {"config": learner.config.model_dump(mode="json")}
    skillset = Skillset.from_checkpoint(Checkpoint(meta=meta, arrays=learner.arrays()))
    data = evaluation.collect_samples(skillset, 6000, seed=3)
    return evaluation.score_samples(data.z, data.s_n, data.l, 2, seed=3, steps=1500).nats


@pytest.fixture(scope="module")
def trained() -> tuple[Learner, float, float]:
    """A four-rooms run of ``TRAIN_UPDATES`` updates: the learner and its nats before, after."""
    learner = Learner(Config.model_validate(FOUR_ROOMS))
    untrained = quick_nats(learner)
    for _ in range(TRAIN_UPDATES):
        learner.step()
    return learner, untrained, quick_nats(learner)


@pytest.mark.slow
def test_the_critics_gradient_points_along_the_autodiff_gradient_on_a_frozen_state(
    trained,
) -> None:
    learner, _, _ = trained
    frozen = learner.state
    cosines = []
    for seed in range(8):  # several updates, each from the same frozen mid-training state
        _, metrics = learner.update(frozen, jax.random.PRNGKey(1000 + seed))
        cosines.append(float(metrics["gradient_cosine_vs_copies"]))
    print(f"mean cosine {np.mean(cosines):.3f} over {len(cosines)} updates")  # shown with -s
    assert np.mean(cosines) >= 0.3, cosines


@pytest.mark.slow
def test_a_short_run_gains_well_over_its_untrained_skillset(trained) -> None:
    learner, untrained, after = trained
    assert learner.counters["updates"] == TRAIN_UPDATES
    print(f"nats {untrained:.3f} untrained, {after:.3f} after {TRAIN_UPDATES} updates")
    assert after >= untrained + 1.5, (untrained, after)
