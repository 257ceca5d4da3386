"""The ``pathwise`` estimator: one shared set of reward functions, the skillset moved by autodiff.

With the reward functions held at their current fit, ``R(s0, l, theta)`` is differentiable in
``theta`` and ``log l`` through the policy's actions, the latent model and the KL critic (the
environment itself is never differentiated). Each update alternates ``every`` Eq.-7 steps of the
reward functions with one Adam step of the skillset, ``policy.steps_per_update`` times, all in
one jitted function of nested ``lax.scan``s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from backends.jax import objective, steps
from backends.jax.networks import CANDIDATE_FEATURES
from opeb_cli.config import Config


def decaying(config: Config, lr: float, steps_per_update: int) -> optax.Schedule:
    """``lr`` decayed linearly to ``lr * policy.lr_final_fraction`` over the update budget."""
    return optax.linear_schedule(
        lr, lr * config.policy.lr_final_fraction, config.budget.updates * steps_per_update
    )


def skillset_step(problem, config: Config, policy_opt, side_opt, state: dict, key: jax.Array):
    """One ascent step of ``R`` in ``theta`` (and ``log l`` when it is learned)."""
    k_u, k_e = jax.random.split(key)
    batch, latent_dim = config.policy.batch, config.reward.latent_dim
    u = jax.random.uniform(k_u, (batch, problem.skill_dim)) - 0.5
    latent_noise = jax.random.normal(k_e, (batch, latent_dim))
    cand = jnp.zeros((CANDIDATE_FEATURES,))
    nets = jax.lax.stop_gradient(state["nets"])

    def neg_reward(params):
        terms = objective.skillset_reward(
            problem, nets, params[0], params[1], u, latent_noise, cand
        )
        return -terms["reward"], terms

    (_, terms), (g_theta, g_side) = jax.value_and_grad(neg_reward, has_aux=True)(
        (state["theta"], state["log_side"])
    )
    terms = {**terms, "grad_norm_theta": jnp.linalg.norm(g_theta), "grad_log_side": g_side}
    return steps.descend_skillset(config, policy_opt, side_opt, state, g_theta, g_side), terms


def make_update(problem, config: Config):
    """The jitted phase-2 update ``(state, key) -> (state, metrics)`` and the optimisers' init."""
    optimiser = optax.adam(config.reward.lr)
    kl_optimiser = optax.adam(config.reward.kl_critic_lr)
    rounds = min(config.policy.steps_per_update, config.reward.inner_steps)
    policy_opt = optax.adam(decaying(config, config.policy.lr, rounds), b1=config.policy.adam_beta1)
    side_opt = optax.adam(decaying(config, config.skill_side.lr, rounds))
    every = max(1, config.reward.inner_steps // rounds)
    reward_round = steps.make_reward_round(problem, config, optimiser, kl_optimiser, every)

    def one_round(state, key):
        k_reward, k_skill = jax.random.split(key)
        state, reward_metrics = reward_round(state, k_reward)
        state, skill_metrics = skillset_step(problem, config, policy_opt, side_opt, state, k_skill)
        return state, {**reward_metrics, **skill_metrics}

    def update(state, key):
        state, metrics = jax.lax.scan(one_round, state, jax.random.split(key, rounds))
        return state, steps.mean_metrics(metrics)

    def init_opt(nets, theta, log_side):
        return {
            "reward_opt": steps.init_reward_opt_state(optimiser, kl_optimiser, nets),
            "policy_opt": policy_opt.init(theta),
            "side_opt": side_opt.init(log_side),
        }

    return jax.jit(update), init_opt
