"""Goal-conditioned RL: variational GCRL (Choi et al. 2021), and RIG (Nair et al. 2018) on images.

The skill is the goal. Goals come from a fixed distribution, uniform on the cube of side
``gcrl.goal_side``, and the skill ``z`` the evaluation draws from that cube is the goal itself:

- on low-dimensional tasks a goal is a state: ``z`` is compared with all of ``s_n`` (the agent's
  position, and the object's in pick-and-place), so ``d`` must equal the state's size;
- on image tasks (RIG) a goal is a latent of a VAE (:mod:`backends.jax.baselines.vae`) trained on
  the observed images, kept in a replay buffer; ``z`` is compared with the encoder's mean of
  ``s_n``.

The reward of reaching ``s_n`` for goal ``z`` is the log-density of a fixed posterior,
``log N(z; goal(s_n), gcrl.goal_std^2 I)`` (variational GCRL: VIC with a fixed posterior), and
the goal-conditioned policy, which maps the goal to one open-loop action, follows its antithetic
policy gradient (:mod:`backends.jax.baselines.common`) with one Adam step per update.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from backends import core
from backends.jax import replay
from backends.jax.baselines import common
from backends.jax.baselines.runner import Algorithm
from backends.jax.baselines.vae import Vae
from environments import get_environment
from opeb_cli.config import Config, abstraction_encoder_sizes


def make(config: Config) -> Algorithm:
    """GCRL (RIG on image tasks) for ``config``'s environment as pure functions."""
    env = get_environment(config.env)
    gcrl = config.gcrl
    images = env.image_shape is not None
    if not images and env.obs_dim != env.skill_dim:
        raise ValueError(
            f"GCRL on {env.name}: a goal is a state, but the state has {env.obs_dim} values "
            f"and the skill {env.skill_dim}"
        )
    policy = common.Policy.of(config, env)
    policy_opt = optax.adam(config.policy.lr)
    vae_opt = optax.adam(gcrl.vae_lr)
    vae = (
        Vae(
            obs_dim=env.obs_dim,
            latent_dim=env.skill_dim,
            hidden=tuple(gcrl.vae_hidden),
            encoder_sizes=tuple(abstraction_encoder_sizes(env)),
            image_shape=env.image_shape,
            activation=config.reward.activation,
            beta=gcrl.vae_beta,
        )
        if images
        else None
    )
    batch, sigma = gcrl.skills_per_update, gcrl.exploration_noise
    log_side = jnp.asarray(np.log(gcrl.goal_side), jnp.float32)
    log_goal_std = float(np.log(gcrl.goal_std))

    def init(key):
        k_theta, k_vae, k_u, k_env = jax.random.split(key, 4)
        theta = policy.init(k_theta, config.policy.init_scale)
        state = {"theta": theta, "log_side": log_side, "policy_opt": policy_opt.init(theta)}
        if vae is None:
            return state, 0
        params = vae.init(k_vae)
        _, z = common.skills(k_u, batch, env.skill_dim, log_side)
        a = policy.actions(theta, z)
        s_n = common.execute(env, a, k_env)
        buffer = replay.empty(config.interaction.replay_capacity, env.obs_dim, env.action_dim)
        s0 = jnp.zeros_like(s_n)
        state = {
            **state,
            "vae": params,
            "vae_opt": vae_opt.init(params),
            "obs_stats": common.observation_stats(s_n),
            "replay": replay.add(buffer, s0, a, s_n),
        }
        return state, batch

    def fit_vae(state, key):
        mean, std = state["obs_stats"]

        def one(carry, step_key):
            params, opt_state = carry
            k_r, k_n = jax.random.split(step_key)
            _, s_r = replay.sample(state["replay"], k_r, (config.reward.batch,))
            noise = jax.random.normal(k_n, (config.reward.batch, env.skill_dim))
            (loss, terms), grads = jax.value_and_grad(vae.loss, has_aux=True)(
                params, (s_r - mean) / std, noise
            )
            updates, opt_state = vae_opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), terms

        (params, opt_state), terms = jax.lax.scan(
            one, (state["vae"], state["vae_opt"]), jax.random.split(key, gcrl.vae_steps)
        )
        metrics = {name: jnp.mean(value) for name, value in terms.items()}
        return {**state, "vae": params, "vae_opt": opt_state}, metrics

    def goal_of(state, s_n):
        if vae is None:
            return s_n
        mean, std = state["obs_stats"]
        return vae.encode(state["vae"], (s_n - mean) / std)[0]

    def update(state, key):
        k_u, k_eps, k_plus, k_minus, k_vae = jax.random.split(key, 5)
        theta = state["theta"]
        _, goals = common.skills(k_u, batch, env.skill_dim, state["log_side"])
        explored = common.explore(policy, theta, goals, sigma, k_eps)
        s_plus = common.execute(env, explored.a_plus, k_plus)
        s_minus = common.execute(env, explored.a_minus, k_minus)
        metrics = {}
        if vae is not None:
            a = jnp.concatenate([explored.a_plus, explored.a_minus])
            s_n = jnp.concatenate([s_plus, s_minus])
            buffer = replay.add(state["replay"], jnp.zeros_like(s_n), a, s_n)
            state, metrics = fit_vae({**state, "replay": buffer}, k_vae)
        log_std = jnp.full_like(goals, log_goal_std)
        r_plus = core.gaussian_log_prob(goals, goal_of(state, s_plus), log_std)
        r_minus = core.gaussian_log_prob(goals, goal_of(state, s_minus), log_std)
        ascent = common.policy_gradient(policy, theta, goals, explored, r_plus, r_minus, sigma)
        updates, policy_state = policy_opt.update(-ascent, state["policy_opt"], theta)
        new_state = {
            **state,
            "theta": optax.apply_updates(theta, updates),
            "policy_opt": policy_state,
        }
        distance = jnp.linalg.norm(goals - goal_of(state, s_plus), axis=-1)
        metrics = {
            **metrics,
            "reward": jnp.mean(0.5 * (r_plus + r_minus)),
            "goal_distance": jnp.mean(distance),
            "grad_norm_theta": jnp.linalg.norm(ascent),
            "actions_finite": common.all_finite(explored.a_plus, explored.a_minus),
        }
        return new_state, metrics

    return Algorithm(init=init, update=update, skills_per_update=2 * batch, n_theta=policy.n_theta)
