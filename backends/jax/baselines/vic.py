"""Variational Intrinsic Control (Gregor et al. 2016) with open-loop skills, on-policy.

The skill distribution is fixed: ``z`` uniform on the cube of side ``skill_side.initial``. Each
update executes ``vic.skills_per_update`` skills twice each, with antithetic exploration noise
on the policy's output (:mod:`backends.jax.baselines.common`), fits the posterior
``q(z | s_n)`` (:mod:`backends.jax.baselines.state_posterior`) to those fresh rollouts of the
current policy for ``vic.posterior_steps`` Adam steps, and moves the policy along the
score-function gradient of the reward ``log q(z | s_n)`` (the policy-gradient variant; no
critic), with one Adam step of ``policy.lr``. The posterior is kept from update to update.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from backends import core
from backends.jax.baselines import common
from backends.jax.baselines.runner import Algorithm
from backends.jax.baselines.state_posterior import StatePosterior
from environments import get_environment
from opeb_cli.config import Config


def make(config: Config) -> Algorithm:
    """VIC for ``config``'s environment as pure functions."""
    env = get_environment(config.env)
    vic = config.vic
    policy = common.Policy.of(config, env)
    posterior = StatePosterior.of(config, env, vic.posterior_hidden)
    policy_opt = optax.adam(config.policy.lr)
    posterior_opt = optax.adam(vic.posterior_lr)
    batch, sigma = vic.skills_per_update, vic.exploration_noise
    log_side = jnp.asarray(np.log(config.skill_side.initial), jnp.float32)

    def init(key):
        k_theta, k_post, k_u, k_env = jax.random.split(key, 4)
        theta = policy.init(k_theta, config.policy.init_scale)
        nets = posterior.init(k_post)
        _, z = common.skills(k_u, batch, env.skill_dim, log_side)
        s_n = common.execute(env, policy.actions(theta, z), k_env)
        state = {
            "theta": theta,
            "log_side": log_side,
            "nets": nets,
            "obs_stats": common.observation_stats(s_n),
            "policy_opt": policy_opt.init(theta),
            "posterior_opt": posterior_opt.init(nets),
        }
        return state, batch

    def update(state, key):
        k_u, k_eps, k_plus, k_minus, k_fit = jax.random.split(key, 5)
        theta = state["theta"]
        u, z = common.skills(k_u, batch, env.skill_dim, state["log_side"])
        explored = common.explore(policy, theta, z, sigma, k_eps)
        s_plus = common.execute(env, explored.a_plus, k_plus)
        s_minus = common.execute(env, explored.a_minus, k_minus)
        nets, posterior_state, fit_loss = posterior.fit(
            posterior_opt,
            state["nets"],
            state["posterior_opt"],
            jnp.concatenate([s_plus, s_minus]),
            jnp.concatenate([u, u]),
            state["obs_stats"],
            k_fit,
            vic.posterior_steps,
        )
        h_z = core.skill_entropy(env.skill_dim, jnp.exp(state["log_side"]))
        r_plus = h_z + posterior.log_prob(nets, s_plus, u, state["obs_stats"], None)
        r_minus = h_z + posterior.log_prob(nets, s_minus, u, state["obs_stats"], None)
        ascent = common.policy_gradient(policy, theta, z, explored, r_plus, r_minus, sigma)
        updates, policy_state = policy_opt.update(-ascent, state["policy_opt"], theta)
        new_state = {
            **state,
            "theta": optax.apply_updates(theta, updates),
            "nets": nets,
            "policy_opt": policy_state,
            "posterior_opt": posterior_state,
        }
        metrics = {
            "reward": jnp.mean(0.5 * (r_plus + r_minus)),
            "posterior_loss": fit_loss,
            "grad_norm_theta": jnp.linalg.norm(ascent),
            "actions_finite": common.all_finite(explored.a_plus, explored.a_minus),
        }
        return new_state, metrics

    return Algorithm(init=init, update=update, skills_per_update=2 * batch, n_theta=policy.n_theta)
