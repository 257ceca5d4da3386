"""Exploration in skillset space: a phase's skills split into greedy ones and perturbed groups.

With ``interaction.explore_scale > 0`` each phase executes its first skills with the greedy
``theta`` and the rest with ``explore_groups`` perturbed skillsets ``theta + scale * noise``
(docs/algorithm.md, "Exploring in skillset space"). Checked on both backends: the layout, that
the greedy share is exactly the greedy policy, that each group is one skillset (the same skill
gives the same action inside a group and different ones across groups), that the noise shrinks
with the scale, and that the on-policy KL is measured on the greedy skills only.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

import presets
from opeb_cli.config import Config, exploring_layout


def explore_config(scale: float = 0.3, **interaction) -> Config:
    raw = presets.load("smoke")
    raw.update(
        {
            "env": "four-rooms-pick-place",
            "interaction": {
                "skills_per_phase": 16,
                "replay_capacity": 64,
                "explore_scale": scale,
                "explore_fraction": 0.5,
                "explore_groups": 2,
                **interaction,
            },
            "policy": {"hidden": [8], "batch": 16, "steps_per_update": 1, "init_scale": 1.0},
            "reward": {"inner_steps": 1, "batch": 16, "hidden": [16]},
        }
    )
    return Config.model_validate(raw)


def test_the_layout_puts_the_greedy_skills_first_and_shares_the_rest_equally() -> None:
    assert exploring_layout(explore_config().interaction) == (8, 4)
    assert exploring_layout(explore_config(0.0).interaction) == (16, 0)
    # 16 x 0.4 = 6.4 exploring skills: 3 groups of 2, the leftover skills stay greedy.
    layout = exploring_layout(explore_config(explore_fraction=0.4, explore_groups=3).interaction)
    assert layout == (10, 2)


def test_a_yaml_scale_in_exponent_notation_is_read_as_a_number() -> None:
    raw = yaml.safe_load("interaction:\n  explore_scale: 1e-1\n")
    assert raw["interaction"]["explore_scale"] == "1e-1"  # PyYAML leaves it a string
    assert Config.model_validate(raw).interaction.explore_scale == pytest.approx(0.1)


def test_more_groups_than_exploring_skills_is_refused_with_a_clear_error() -> None:
    message = "explore_groups=9 perturbed skillsets cannot share 8"
    with pytest.raises(ValidationError, match=message):
        explore_config(explore_groups=9)
    explore_config(0.0, explore_groups=9)  # without exploration the groups are never used
    with pytest.raises(ValidationError, match="applies to algo opeb only; the vic baseline"):
        Config.model_validate({"algo": "vic", "interaction": {"explore_scale": 0.1}})


def jax_phase_actions(config: Config) -> Callable[[float, np.ndarray], tuple[np.ndarray, ...]]:
    jax = pytest.importorskip("jax")
    from backends.jax import learner as jax_learner

    learner = jax_learner.Learner(config)
    theta = learner.state["theta"]

    def act(scale: float, z: np.ndarray) -> tuple[np.ndarray, ...]:
        interaction = config.interaction.model_copy(update={"explore_scale": scale})
        zj = jax.numpy.asarray(z)
        key = jax.random.PRNGKey(3)
        a = jax_learner.phase_actions(learner.problem, interaction, theta, zj, key)
        return np.asarray(a), np.asarray(learner.problem.actions(theta, zj))

    return act


def torch_phase_actions(config: Config) -> Callable[[float, np.ndarray], tuple[np.ndarray, ...]]:
    torch = pytest.importorskip("torch")
    from backends.torch import learner as torch_learner

    learner = torch_learner.Learner(config)
    theta = learner.state.theta

    def act(scale: float, z: np.ndarray) -> tuple[np.ndarray, ...]:
        interaction = config.interaction.model_copy(update={"explore_scale": scale})
        zt, generator = torch.as_tensor(z), torch.Generator().manual_seed(3)
        with torch.no_grad():
            a = torch_learner.phase_actions(learner.problem, interaction, theta, zt, generator)
            return a.numpy(), learner.problem.actions(theta, zt).numpy()

    return act


PHASE_ACTIONS = {"jax": jax_phase_actions, "torch": torch_phase_actions}


@pytest.mark.parametrize("backend", sorted(PHASE_ACTIONS))
def test_each_group_executes_one_perturbed_skillset_and_the_greedy_share_is_greedy(
    backend: str,
) -> None:
    config = explore_config()
    act = PHASE_ACTIONS[backend](config)
    greedy, per_group = exploring_layout(config.interaction)
    rng = np.random.default_rng(0)
    one_skill = np.repeat(rng.uniform(-0.5, 0.5, (1, 4)).astype(np.float32), 16, axis=0)
    a, greedy_a = act(0.3, one_skill)
    assert a.shape == (16, 15)
    np.testing.assert_allclose(a[:greedy], greedy_a[:greedy], atol=1e-6)
    groups = a[greedy:].reshape(2, per_group, 15)
    # The same skill gets one action inside a group (one skillset), another one across groups.
    np.testing.assert_allclose(groups, np.broadcast_to(groups[:, :1], groups.shape), atol=1e-6)
    assert np.abs(groups[0, 0] - groups[1, 0]).max() > 1e-2
    assert np.abs(groups[:, 0] - greedy_a[:1]).max() > 1e-2
    # Distinct skills inside a group still get distinct actions from it.
    skills = rng.uniform(-0.5, 0.5, (16, 4)).astype(np.float32)
    spread, greedy_spread = act(0.3, skills)
    np.testing.assert_allclose(spread[:greedy], greedy_spread[:greedy], atol=1e-6)
    assert np.abs(np.diff(spread[greedy : greedy + per_group], axis=0)).max() > 1e-3
    # A ten times smaller scale moves the actions about ten times less from the greedy ones.
    small = np.abs(act(0.003, skills)[0] - greedy_spread)[greedy:].mean()
    large = np.abs(act(0.03, skills)[0] - greedy_spread)[greedy:].mean()
    assert 7 < large / small < 13


def test_the_on_policy_kl_is_measured_on_the_greedy_skills_only() -> None:
    pytest.importorskip("jax")
    torch = pytest.importorskip("torch")
    import jax.numpy as jnp

    from backends.jax import learner as jax_learner
    from backends.jax import objective
    from backends.jax.networks import CANDIDATE_FEATURES
    from backends.torch import learner as torch_learner

    config = explore_config()
    learner = jax_learner.Learner(config)
    state = learner.state
    rng = np.random.default_rng(1)
    a = rng.uniform(-0.2, 0.2, (16, 15)).astype(np.float32)
    s_n = rng.uniform(-1, 1, (16, 4)).astype(np.float32)
    cand = jnp.zeros((CANDIDATE_FEATURES,))
    kl = np.asarray(
        objective.latent_kl(learner.problem, state["nets"], a, s_n, state["obs_stats"], cand)
    )
    assert abs(kl[:8].mean() - kl.mean()) > 1e-3  # the check below can tell the two apart
    _, measured = learner._store_and_measure(state, jnp.asarray(a), jnp.asarray(s_n))
    assert float(measured["kl_onpolicy_measured"]) == pytest.approx(kl[:8].mean(), rel=1e-5)
    # The torch learner, from the JAX learner's arrays, measures the same.
    tl = torch_learner.Learner(config)
    tl.restore(learner.arrays(), dict(learner.counters))
    measured = tl._measure(torch.as_tensor(a), torch.as_tensor(s_n))
    assert measured["kl_onpolicy_measured"] == pytest.approx(kl[:8].mean(), rel=1e-4)


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_an_exploring_run_trains_and_stores_every_executed_skill(
    backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip(backend)
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")
    config = explore_config().model_copy(update={"backend": backend})
    if backend == "jax":
        from backends.jax.learner import Learner
    else:
        from backends.torch.learner import Learner
    learner = Learner(config)
    for _ in range(2):
        metrics = learner.step()
    assert np.isfinite(metrics["reward"]) and np.isfinite(metrics["kl_onpolicy_measured"])
    assert learner.counters["skills_executed"] == 32
