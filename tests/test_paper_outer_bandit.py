"""The ``paper`` estimator's outer bandit moves ``l`` toward the known optimum (point (b)).

On a one-dimensional channel ``s_n = clip(tanh(z) + 0.1 n)`` with ``theta`` held, whose mutual
information as a function of ``l`` is computed here by quadrature, the outer bandit moves ``l``
toward the optimum from below and from above. Points (a) and (c) are in
``test_paper_estimator.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("jax")

import jax.numpy as jnp  # noqa: E402

from backends.jax import learner as learner_module  # noqa: E402
from backends.jax.learner import Learner  # noqa: E402
from environments.base import Environment, NoiseSpec  # noqa: E402
from opeb_cli.config import Config  # noqa: E402

CHANNEL_NOISE = 0.1
CHANNEL_UPDATES = 45


def channel_rollout(a, noise):
    """``s_n = clip(a + 0.1 n, -1.5, 1.5)``: one step, the observation is the state."""
    s = jnp.clip(a + CHANNEL_NOISE * noise["n"], -1.5, 1.5)
    return s[:, None, :], s[:, None, :]


CHANNEL = Environment(
    name="channel",
    description="a = tanh(z) through Gaussian noise, clipped",
    n_steps=1,
    primitive_low=(-1.0,),
    primitive_high=(1.0,),
    obs_dim=1,
    skill_dim=1,
    truth_dim=1,
    s0=(0.0,),
    truth_s0=(0.0,),
    noise={"n": NoiseSpec((1,), "normal")},
    rollout=channel_rollout,
)


def channel_information(side: float) -> float:
    """``I(Z; S_n)`` for ``z ~ U[-l/2, l/2]``, ``a = tanh(z)``, by quadrature (clipping at 1.5
    is 15 noise stds away from the actions and changes nothing measurable)."""
    z = np.linspace(-side / 2, side / 2, 2001)
    s = np.linspace(-1.6, 1.6, 4001)
    density = np.exp(-0.5 * ((s[:, None] - np.tanh(z)[None]) / CHANNEL_NOISE) ** 2).mean(1)
    density /= CHANNEL_NOISE * math.sqrt(2 * math.pi)
    entropy = -np.sum(density * np.log(density + 1e-300)) * (s[1] - s[0])
    return entropy - 0.5 * math.log(2 * math.pi * math.e * CHANNEL_NOISE**2)


def channel_learner(monkeypatch, initial: float) -> Learner:
    monkeypatch.setattr(learner_module, "get_environment", lambda name: CHANNEL)
    config = Config.model_validate(
        {
            "env": "channel",
            "estimator": "paper",
            "budget": {"updates": CHANNEL_UPDATES},
            "interaction": {"skills_per_phase": 128, "replay_capacity": 1024},
            "policy": {"hidden": [], "lr": 1.0e-9},  # theta held: a = tanh(z)
            "skill_side": {"lr": 0.03, "noise": 0.2, "maximum": 30.0},
            "reward": {"inner_steps": 20, "batch": 128, "hidden": [32, 32], "latent_dim": 1},
            "paper": {"inner_steps": 10, "batch": 128, "copy_lr": 3.0e-3},
        }
    )
    learner = Learner(config)
    identity = jnp.asarray([0.0, 1.0, 0.0])  # W = [[0], [1]] on [s0, z], b = 0
    lam = {"base": identity, "slope": jnp.zeros(3)}
    # One config for both starts (so the second run reuses the first one's compiled update):
    # l starts at ``initial`` by setting f_psi's output, and f_lambda does not depend on l.
    log_side = jnp.asarray(math.log(initial), jnp.float32)
    learner.state = {**learner.state, "theta": identity, "lambda": lam, "log_side": log_side}
    return learner


@pytest.mark.slow
@pytest.mark.parametrize("initial", [0.7, 14.0])
def test_the_outer_bandit_moves_l_toward_the_known_optimum(monkeypatch, initial: float) -> None:
    sides = np.geomspace(0.2, 30.0, 121)
    best = float(sides[np.argmax([channel_information(side) for side in sides])])
    assert 3.0 < best < 5.0  # the channel's optimum lies between the two starts
    learner = channel_learner(monkeypatch, initial)
    for _ in range(CHANNEL_UPDATES):
        learner.step()
    side = float(np.exp(learner.state["log_side"]))
    toward = 1.0 if initial < best else -1.0
    moved = toward * (math.log(side) - math.log(initial))
    print(f"l from {initial} to {side:.3f}, optimum {best:.2f}")
    assert moved > 0.3, (initial, side, best)
