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
def trained() -> tuple[Learner, float, float, dict]:
    """A four-rooms run of ``TRAIN_UPDATES`` updates: the learner, its nats before and after,
    and its state halfway through."""
    learner = Learner(Config.model_validate(FOUR_ROOMS))
    untrained = quick_nats(learner)
    for update in range(1, TRAIN_UPDATES + 1):
        learner.step()
        if update == TRAIN_UPDATES // 2:
            halfway = learner.state
    return learner, untrained, quick_nats(learner), halfway


def frozen_cosine(learner: Learner, frozen: dict) -> float:
    """The mean ``gradient_cosine_vs_copies`` of 8 updates, each from the ``frozen`` state."""
    cosines = []
    for seed in range(8):  # several updates, each from the same frozen state
        _, metrics = learner.update(frozen, jax.random.PRNGKey(1000 + seed))
        cosines.append(float(metrics["gradient_cosine_vs_copies"]))
    return float(np.mean(cosines))


@pytest.mark.slow
def test_the_critics_gradient_points_along_the_autodiff_gradient_on_a_frozen_state(
    trained,
) -> None:
    """Averaged over two frozen states of the run, halfway (update 50) and at its end (update
    100): the estimator's cosine falls as training goes on (measured on training seed 0 at
    updates 25, 50, 75 and 100: 0.79, 0.68, 0.71, 0.28; seed 1: 0.62, 0.95, 0.65, 0.46), so the
    end state alone rests on its draw. With the estimate's sign flipped (the inner actor
    descending J) the two states read -0.98 and -0.89, and the run gains nothing."""
    learner, _, _, halfway = trained
    cosines = [frozen_cosine(learner, halfway), frozen_cosine(learner, learner.state)]
    print(f"mean cosines {np.round(cosines, 3)}")  # shown with -s
    assert np.mean(cosines) >= 0.3, cosines


@pytest.mark.slow
def test_a_short_run_gains_well_over_its_untrained_skillset(trained) -> None:
    learner, untrained, after, _ = trained
    assert learner.counters["updates"] == TRAIN_UPDATES
    print(f"nats {untrained:.3f} untrained, {after:.3f} after {TRAIN_UPDATES} updates")
    assert after >= untrained + 1.5, (untrained, after)


def test_the_outer_critic_reads_the_inner_critics_along_the_inner_actor() -> None:
    """The critics' ``vx`` is an offset from ``f_lambda(s0, l~)``, so the outer critic's targets
    ``Q_kappa_i(s0, l~, f_lambda(s0, l~)_i)`` are read at ``vx = 0`` whatever the slope: inner
    critics with a slope in ``theta_i`` only (``[0, 1, 0, 0]``) and a steep inner actor must
    give the outer actor (almost) no gradient. Read at the absolute offset, as an earlier
    version did, they gave it 4.8 (the slope counted twice: once in the copies' candidates, once
    in the reading)."""
    config = Config.model_validate({
        **FOUR_ROOMS,
        "policy": {"hidden": [2], "lr": 3.0e-3},
        "reward": {"inner_steps": 1, "batch": 16, "hidden": [8], "kl_critics": 1},
        "paper": {"inner_steps": 1, "batch": 8, "copy_lr": 0.0, "critic_lr": 1e-9},
    })
    learner = Learner(config)
    learner.step()
    state = learner.state
    kappa = np.zeros(np.shape(state["kappa"]), np.float32)
    kappa[:, 1] = 1.0
    lam = {**state["lambda"], "slope": jax.numpy.full_like(state["lambda"]["slope"], 0.5)}
    state = {**state, "kappa": jax.numpy.asarray(kappa), "lambda": lam,
             "theta": lam["base"] + 0.5 * (state["log_side"] - np.log(config.skill_side.initial))}
    _, metrics = learner.update(state, jax.random.PRNGKey(7))
    assert abs(float(metrics["grad_log_side"])) < 0.5, float(metrics["grad_log_side"])
