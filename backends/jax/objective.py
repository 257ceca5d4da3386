"""OPEB's objective in JAX: the reward of a skillset and the losses of its reward functions.

Composes the shared math of :mod:`backends.core` with the JAX networks. Names: ``nets`` holds the
latent model ``p_eta(z_n | a)``, the abstraction ``p_alpha(z_n | s_n)``, the posterior
``q_phi(u | z_n)`` (over the normalised skill ``u = z / l``) and the KL-critic ensemble
``Q_gamma^KL(a)``. ``cand`` is the candidate feature each network gets after its input (zeros for
the shared networks; a copy's normalised parameter perturbation for the per-parameter copies).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from backends import core
from backends.jax import replay
from backends.jax.networks import ENCODER, KEYPOINTS


@dataclass(frozen=True)
class Problem:
    """The static shape of the task: policy layout, bounds and network settings."""

    policy_sizes: tuple[int, ...]
    policy_activation: str
    reward_activation: str
    skill_dim: int
    s0: tuple[float, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    kl_pessimism: float
    kl_estimator: str
    kl_balance: float = 0.5
    latent_min_log_std: float = core.LOG_STD_MIN
    replay_recent: int = 0
    replay_recent_fraction: float = 0.0
    image_shape: tuple[int, int, int] | None = None

    def draw_replay(self, buffer: dict, key: jax.Array, shape: tuple[int, ...]):
        """A replay batch, part of it from the newest phase (``interaction.recent_fraction``)."""
        return replay.sample(buffer, key, shape, self.replay_recent, self.replay_recent_fraction)

    def actions(self, theta: jax.Array, z: jax.Array) -> jax.Array:
        return core.policy_actions(
            theta,
            self.policy_sizes,
            jnp.asarray(self.s0, jnp.float32),
            z,
            jnp.asarray(self.action_low, jnp.float32),
            jnp.asarray(self.action_high, jnp.float32),
            self.policy_activation,
        )

    def scale_actions(self, a: jax.Array) -> jax.Array:
        low = jnp.asarray(self.action_low, jnp.float32)
        high = jnp.asarray(self.action_high, jnp.float32)
        return (a - 0.5 * (high + low)) / (0.5 * (high - low))


def _with_candidate(x: jax.Array, cand: jax.Array) -> jax.Array:
    return jnp.concatenate([x, jnp.broadcast_to(cand, (*x.shape[:-1], cand.shape[-1]))], axis=-1)


def gaussian(problem: Problem, layers, x: jax.Array, cand: jax.Array):
    """Mean and log std of a Gaussian network at inputs ``x`` with candidate feature ``cand``."""
    return core.gaussian_head(
        core.mlp_apply(layers, _with_candidate(x, cand), problem.reward_activation)
    )


def _latent(problem: Problem, layers, x: jax.Array, cand: jax.Array):
    out = core.mlp_apply(layers, _with_candidate(x, cand), problem.reward_activation)
    return core.latent_head(out, problem.latent_min_log_std)


def latent_of_actions(problem: Problem, nets, a, cand):
    """``p_eta(z_n | a)``: mean and log std of the latent of actions ``a``."""
    return _latent(problem, nets["latent_model"], problem.scale_actions(a), cand)


def latent_of_states(problem: Problem, nets, s_n, obs_stats, cand):
    """``p_alpha(z_n | s_n)``: mean and log std of the latent of observations ``s_n``.

    Images go through the abstraction's pointwise encoder first (``abstraction_encoder``), and
    its keypoint encoder beside it where there is one (``abstraction_keypoints``).
    """
    return _latent(
        problem, nets["abstraction"], abstraction_inputs(problem, nets, s_n, obs_stats), cand
    )


def abstraction_inputs(problem: Problem, nets, s_n, obs_stats) -> jax.Array:
    """What the abstraction's MLP reads: ``s_n`` standardised, then encoded if it is an image
    (the pointwise encoder's coordinates, then any keypoint encoder's keypoints and peaks)."""
    mean, std = obs_stats
    x = (s_n - mean) / std
    if ENCODER in nets:
        return core.side_by_side_features(
            nets[ENCODER], nets.get(KEYPOINTS), x, problem.image_shape, jax.lax.stop_gradient
        )
    return x


def _kl_critic(problem: Problem, layers, a, cand) -> jax.Array:
    """One KL critic's non-negative estimate for actions ``a``: ``[batch]``."""
    x = _with_candidate(problem.scale_actions(a), cand)
    return jax.nn.softplus(core.mlp_apply(layers, x, problem.reward_activation)[..., 0])


def kl_critic_values(problem: Problem, kl_layers, a, cand) -> jax.Array:
    """Every ensemble member's KL estimate for actions ``a``: ``[members, batch]``."""
    return jax.vmap(lambda layers: _kl_critic(problem, layers, a, cand))(kl_layers)


def posterior_log_prob(problem: Problem, nets, a, u, side, latent_noise, cand) -> jax.Array:
    """``log q(z | z_n)`` per skill, ``z_n ~ p_eta(. | a)`` reparameterised by ``latent_noise``."""
    mean, log_std = latent_of_actions(problem, nets, a, cand)
    z_n = mean + jnp.exp(log_std) * latent_noise
    q_mean, q_log_std = gaussian(problem, nets["posterior"], z_n, cand)
    unit = core.gaussian_log_prob(u, q_mean, q_log_std)
    return core.skill_log_prob(unit, problem.skill_dim, side)


def latent_kl(problem: Problem, nets, a, s_n, obs_stats, cand) -> jax.Array:
    """Closed-form ``KL(p_eta(. | a) || p_alpha(. | s_n))`` per transition."""
    mean_p, log_std_p = latent_of_actions(problem, nets, a, cand)
    mean_q, log_std_q = latent_of_states(problem, nets, s_n, obs_stats, cand)
    return core.gaussian_kl(mean_p, log_std_p, mean_q, log_std_q)


def replay_kl(
    problem: Problem, nets, a_r, s_r, obs_stats, kl_noise, cand, balanced: bool = False
) -> jax.Array:
    """Eq. 7's second term per replay transition, closed-form or the paper's one sample.

    ``balanced``: the gradient is split between the latent model and the abstraction by
    ``problem.kl_balance`` (:func:`backends.core.balanced_kl`); the value is the same.
    """
    mean_p, log_std_p = latent_of_actions(problem, nets, a_r, cand)
    mean_q, log_std_q = latent_of_states(problem, nets, s_r, obs_stats, cand)
    balance = problem.kl_balance if balanced else 0.5
    if problem.kl_estimator != "one-sample":
        p, kl_fn = (mean_p, log_std_p), core.gaussian_kl
    else:
        p = (mean_p + jnp.exp(log_std_p) * kl_noise, mean_p, log_std_p)
        kl_fn = core.gaussian_kl_one_sample
    return core.balanced_kl(kl_fn, p, (mean_q, log_std_q), balance, jax.lax.stop_gradient)


def ensemble_std(values: jax.Array) -> jax.Array:
    """Spread of the KL critics over the ensemble axis, with a finite gradient at zero spread."""
    if values.shape[0] == 1:
        return jnp.zeros_like(values[0])
    return jnp.sqrt(jnp.var(values, axis=0) + 1e-8)


def kl_penalty(problem: Problem, values: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The ensemble's mean KL prediction, and what the skillset pays: mean + pessimism x std."""
    kl_mean = jnp.mean(values, axis=0)
    penalty = jnp.mean(kl_mean + problem.kl_pessimism * ensemble_std(values))
    return jnp.mean(kl_mean), penalty


def skillset_reward(problem: Problem, nets, theta, log_side, u, latent_noise, cand) -> dict:
    """The reward ``R(s0, l, theta)`` of a skillset and its terms, on one batch of skills ``u``."""
    side = jnp.exp(log_side)
    a = problem.actions(theta, side * u)
    log_q = jnp.mean(posterior_log_prob(problem, nets, a, u, side, latent_noise, cand))
    kl_pred, kl_penalty_value = kl_penalty(
        problem, kl_critic_values(problem, nets["kl_critic"], a, cand)
    )
    h_z = core.skill_entropy(problem.skill_dim, side)
    return {
        "reward": core.reward(h_z, log_q, kl_penalty_value),
        "h_z": h_z,
        "log_q": log_q,
        "kl_pred": kl_pred,
        "kl_penalty": kl_penalty_value,
    }


def reward_function_loss(
    problem: Problem,
    nets,
    theta,
    log_side,
    u,
    latent_noise,
    a_r,
    s_r,
    obs_stats,
    kl_noise,
    cand,
    kl_weight=1.0,
    free_nats=0.0,
):
    """Minus Eq. 7 for the latent model, abstraction and posterior; the skillset is held fixed.

    The terms returned beside it include the candidate skillset's actions ``a``.
    """
    side = jnp.exp(log_side)
    a = problem.actions(theta, side * u)
    log_q = jnp.mean(posterior_log_prob(problem, nets, a, u, side, latent_noise, cand))
    kl = jnp.mean(replay_kl(problem, nets, a_r, s_r, obs_stats, kl_noise, cand, balanced=True))
    objective = core.reward_function_objective(log_q, kl, kl_weight, free_nats)
    return -objective, {"log_q": log_q, "kl_replay": kl, "a": a}


def candidate_loss_and_reward(
    problem: Problem, nets, theta, log_side, u, latent_noise, a_r, s_r, obs_stats, kl_noise, cand
):
    """A candidate skillset's Eq.-7 loss (for its copy's reward functions) and its reward
    ``R(s0, l~, theta~)`` under those functions (the pessimistic KL critics' penalty included)."""
    neg_j, terms = reward_function_loss(
        problem, nets, theta, log_side, u, latent_noise, a_r, s_r, obs_stats, kl_noise, cand
    )
    _, penalty = kl_penalty(problem, kl_critic_values(problem, nets["kl_critic"], terms["a"], cand))
    h_z = core.skill_entropy(problem.skill_dim, jnp.exp(log_side))
    return neg_j, core.reward(h_z, terms["log_q"], penalty)


def kl_critic_loss(problem: Problem, kl_layers, nets, a_rk, s_rk, obs_stats, kl_noise, cand):
    """Regression of each ensemble member on the replay KL of its own batch (targets fixed)."""
    targets = jax.lax.stop_gradient(
        jax.vmap(lambda a, s, n: replay_kl(problem, nets, a, s, obs_stats, n, cand))(
            a_rk, s_rk, kl_noise
        )
    )
    predictions = jax.vmap(lambda layers, a: _kl_critic(problem, layers, a, cand))(kl_layers, a_rk)
    return jnp.mean((predictions - targets) ** 2), jnp.mean(targets)
