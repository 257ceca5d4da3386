"""The JAX learner end to end: checkpoints reproduce the policy, and the smoke preset learns."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jax")

import jax.numpy as jnp  # noqa: E402

import presets  # noqa: E402
from backends.jax.learner import Learner  # noqa: E402
from opeb_cli import evaluation  # noqa: E402
from opeb_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402


def smoke_config(**overrides) -> Config:
    raw = presets.load("smoke")
    raw.update(overrides)
    return Config.model_validate(raw)


def skillset_of(learner: Learner) -> Skillset:
    meta = {"config": learner.config.model_dump(mode="json")}
    return Skillset.from_checkpoint(Checkpoint(meta=meta, arrays=learner.arrays()))


def test_checkpoint_round_trip_reproduces_the_policy_actions(tmp_path):
    learner = Learner(smoke_config())
    for _ in range(3):
        learner.step()
    path = save_checkpoint(
        tmp_path / "run.ckpt",
        Checkpoint(
            meta={"config": learner.config.model_dump(mode="json")}, arrays=learner.arrays()
        ),
    )
    loaded = Skillset.from_checkpoint(load_checkpoint(path))
    z = np.random.default_rng(0).uniform(-0.5, 0.5, (64, 2)).astype(np.float32) * loaded.side
    expected = np.asarray(learner.problem.actions(learner.state["theta"], jnp.asarray(z)))
    np.testing.assert_allclose(loaded.actions(z), expected, atol=1e-5)
    assert loaded.side == pytest.approx(float(np.exp(learner.state["log_side"])), rel=1e-6)


def test_learner_counts_every_skill_and_primitive_step():
    config = smoke_config()
    learner = Learner(config)
    learner.step()
    learner.step()
    per_phase = config.interaction.skills_per_phase
    assert learner.counters["skills_executed"] == 2 * per_phase
    assert learner.counters["primitive_steps"] == 2 * per_phase * learner.env.n_steps
    assert learner.counters["updates"] == 2


@pytest.mark.parametrize(
    "estimator", ["pathwise", pytest.param("per-parameter", marks=pytest.mark.long)]
)
def test_update_reports_the_reward_terms_and_the_honesty_checks(estimator):
    learner = Learner(smoke_config(estimator=estimator))
    metrics = learner.step()
    for name in (
        "reward",
        "h_z",
        "log_q",
        "kl_replay",
        "kl_pred",
        "kl_onpolicy_measured",
        "kl_onpolicy_predicted",
        "skill_side",
        "updates_per_second",
    ):
        assert np.isfinite(metrics[name]), name
    if estimator == "per-parameter":
        assert -1.0 <= metrics["gradient_cosine_vs_pathwise"] <= 1.0


def quick_nats(learner: Learner) -> float:
    """The evaluation protocol on 6,000 fresh skills with a shorter posterior fit."""
    skillset = skillset_of(learner)
    data = evaluation.collect_samples(skillset, 6000, seed=3)
    return evaluation.score_samples(data.z, data.s_n, data.l, 2, seed=3, steps=1500).nats


def test_smoke_preset_learns_well_above_an_untrained_policy():
    learner = Learner(smoke_config())
    untrained = quick_nats(learner)
    while learner.counters["updates"] < learner.config.budget.updates:
        learner.step()
    trained = quick_nats(learner)
    assert untrained < 0.5, untrained
    assert trained > untrained + 2.0, (untrained, trained)
