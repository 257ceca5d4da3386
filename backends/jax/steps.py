"""Single optimisation steps shared by both estimators: the reward functions and the KL critic.

Each step takes one set of reward networks (shared, or one parameter-specific copy) and is
written for one copy, so the per-parameter estimator simply ``jax.vmap``s it over the copies.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from backends import core
from backends.jax import objective
from backends.jax.networks import CANDIDATE_FEATURES
from backends.jax.objective import Problem


def split_nets(nets: dict) -> tuple[dict, dict]:
    """The Eq.-7 networks and the KL-critic ensemble, separately.

    The Eq.-7 networks are the latent model, the abstraction (and its image encoder, if any)
    and the posterior.
    """
    trainable = {name: layers for name, layers in nets.items() if name != "kl_critic"}
    return trainable, nets["kl_critic"]


def reward_function_step(
    problem: Problem,
    optimiser: optax.GradientTransformation,
    kl_optimiser: optax.GradientTransformation,
    nets: dict,
    opt_state: tuple,
    key: jax.Array,
    theta: jax.Array,
    log_side: jax.Array,
    buffer: dict,
    obs_stats: tuple,
    cand: jax.Array,
    batch: int,
    latent_dim: int,
    skill_dim: int,
    kl_weight: jax.Array | float = 1.0,
    free_nats: jax.Array | float = 0.0,
):
    """One Adam step of Eq. 7 on the reward networks and one of the KL critics' regression."""
    k_u, k_e, k_r, k_n, k_kr, k_kn = jax.random.split(key, 6)
    u = jax.random.uniform(k_u, (batch, skill_dim)) - 0.5
    latent_noise = jax.random.normal(k_e, (batch, latent_dim))
    a_r, s_r = problem.draw_replay(buffer, k_r, (batch,))
    kl_noise = jax.random.normal(k_n, (batch, latent_dim))
    reward_opt, kl_opt = opt_state
    trainable, kl_layers = split_nets(nets)

    def loss(params):
        full = {**params, "kl_critic": kl_layers}
        return objective.reward_function_loss(
            problem, full, theta, log_side, u, latent_noise, a_r, s_r, obs_stats, kl_noise, cand,
            kl_weight,
            free_nats,
        )

    (neg_j, terms), grads = jax.value_and_grad(loss, has_aux=True)(trainable)
    updates, reward_opt = optimiser.update(grads, reward_opt, trainable)
    trainable = optax.apply_updates(trainable, updates)

    kl_layers, kl_opt, (kl_loss, kl_target) = kl_critic_step(
        problem,
        kl_optimiser,
        trainable,
        kl_layers,
        kl_opt,
        (k_kr, k_kn),
        buffer,
        obs_stats,
        cand,
        batch,
        latent_dim,
    )
    metrics = {
        "objective": -neg_j,
        "log_q_train": terms["log_q"],
        "kl_replay": terms["kl_replay"],
        "kl_critic_loss": kl_loss,
        "kl_critic_target": kl_target,
    }
    return {**trainable, "kl_critic": kl_layers}, (reward_opt, kl_opt), metrics


def kl_critic_step(
    problem: Problem,
    kl_optimiser: optax.GradientTransformation,
    reward_nets: dict,
    kl_layers,
    kl_opt,
    keys: tuple[jax.Array, jax.Array],
    buffer: dict,
    obs_stats: tuple,
    cand: jax.Array,
    batch: int,
    latent_dim: int,
):
    """One Adam step of every KL-critic member on the replay KL of its own batch."""
    members = jax.tree_util.tree_leaves(kl_layers)[0].shape[0]
    a_rk, s_rk = problem.draw_replay(buffer, keys[0], (members, batch))
    kl_noise_k = jax.random.normal(keys[1], (members, batch, latent_dim))
    frozen = jax.lax.stop_gradient({**reward_nets, "kl_critic": kl_layers})
    (kl_loss, kl_target), kl_grads = jax.value_and_grad(
        lambda layers: objective.kl_critic_loss(
            problem, layers, frozen, a_rk, s_rk, obs_stats, kl_noise_k, cand
        ),
        has_aux=True,
    )(kl_layers)
    kl_updates, kl_opt = kl_optimiser.update(kl_grads, kl_opt, kl_layers)
    return optax.apply_updates(kl_layers, kl_updates), kl_opt, (kl_loss, kl_target)


def make_reward_round(problem: Problem, config, optimiser, kl_optimiser, n_steps: int):
    """``n_steps`` reward-function steps of the shared networks at the current skillset.

    With ``reward.kl_warmup_steps`` the replay KL's weight follows :func:`backends.core.kl_weight`
    of the steps the shared networks' Adam has taken (its ``count``, kept in the checkpoint).
    """
    cand = jnp.zeros((CANDIDATE_FEATURES,))
    warmup = (config.reward.kl_warmup_steps, config.reward.kl_warmup_start)
    free = (config.reward.kl_free_nats, config.reward.kl_free_steps)

    def reward_round(state: dict, key: jax.Array):
        def inner(carry, step_key):
            nets, opt_state = carry
            # optax.adam's state is (ScaleByAdamState, EmptyState); its count is the steps taken.
            taken = opt_state[0][0].count.astype(jnp.float32)
            weight = core.kl_weight(taken, *warmup)
            free_nats = core.free_nats(taken, *free)
            nets, opt_state, metrics = reward_function_step(
                problem,
                optimiser,
                kl_optimiser,
                nets,
                opt_state,
                step_key,
                state["theta"],
                state["log_side"],
                state["replay"],
                state["obs_stats"],
                cand,
                config.reward.batch,
                config.reward.latent_dim,
                problem.skill_dim,
                weight,
                free_nats,
            )
            if warmup[0] > 0:
                metrics = {**metrics, "kl_weight": weight}
            return (nets, opt_state), metrics

        (nets, opt_state), metrics = jax.lax.scan(
            inner, (state["nets"], state["reward_opt"]), jax.random.split(key, n_steps)
        )
        return {**state, "nets": nets, "reward_opt": opt_state}, mean_metrics(metrics)

    return reward_round


def init_reward_opt_state(
    optimiser: optax.GradientTransformation, kl_optimiser: optax.GradientTransformation, nets: dict
) -> tuple:
    trainable, kl_layers = split_nets(nets)
    return optimiser.init(trainable), kl_optimiser.init(kl_layers)


def descend_skillset(config, policy_opt, side_opt, state: dict, g_theta, g_side) -> dict:
    """One optimiser step of ``theta`` and (when learned) ``log l`` along a loss gradient
    (``theta``'s first held to ``policy.max_grad_norm``)."""
    (g_theta,) = core.clip_to_norm([g_theta], config.policy.max_grad_norm)
    updates, policy_state = policy_opt.update(g_theta, state["policy_opt"], state["theta"])
    log_side, side_state = state["log_side"], state["side_opt"]
    if config.skill_side.learn:
        side_updates, side_state = side_opt.update(g_side, side_state, log_side)
        log_side = jnp.clip(
            log_side + side_updates,
            jnp.log(config.skill_side.minimum),
            jnp.log(config.skill_side.maximum),
        )
    return {
        **state,
        "theta": optax.apply_updates(state["theta"], updates),
        "log_side": log_side,
        "policy_opt": policy_state,
        "side_opt": side_state,
    }


def mean_metrics(metrics: dict) -> dict:
    """Average a scan's stacked metrics over its steps."""
    return {name: jnp.mean(value) for name, value in metrics.items()}
