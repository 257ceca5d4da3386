"""Empowerment Bandits (EB, the paper's section 2.4): each candidate skillset scored by its own I^V.

The same nested bandits as OPEB's ``per-parameter`` estimator, with parameter-specific inner
critics: copy ``i`` (one per policy parameter ``theta_i``, plus one for the skill side ``log l``)
scores an antithetic pair of candidates ``theta + eb.noise * eps * e_i`` and ``... - eps ...``
(for the last copy ``log l +- skill_side.noise * eps``), fits its critic
``Q_kappa_i(eps) = k0 + k1 eps + k2 eps^2`` to their rewards by SGD (``eb.critic_lr``), and the
inner actor ascends ``dJ/dtheta_i = k1_i / eb.noise`` (the outer actor likewise on ``log l``).

The difference from OPEB is the reward: a candidate's reward is its own variational bound
``I^V(Z; S_n | l~, theta~) = H(Z | l~) + mean log q~(z | s_n)``, from ``eb.skills_per_candidate``
on-policy rollouts of that candidate from ``s0`` and a posterior ``q~`` fitted to them. EB uses
the environment as a simulator: both candidates of a pair execute the same skills with the same
environment noise (common random numbers), and every rollout is counted in
``skills_executed``. Per update:

1. the greedy skillset executes ``eb.shared_skills`` skills and the shared posterior
   (:mod:`backends.jax.baselines.state_posterior`) takes ``eb.shared_steps`` Adam steps on them;
   its bound on those rollouts is the update's ``reward``;
2. every candidate's posterior starts from the shared one and takes ``eb.candidate_steps`` Adam
   steps on the candidate's own rollouts (0: the shared posterior scores it as it is);
3. the critics and the skillset step as above. Candidates are ``jax.vmap``-ed over the copies.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from backends import core
from backends.jax import steps
from backends.jax.baselines import common
from backends.jax.baselines.runner import Algorithm
from backends.jax.baselines.state_posterior import StatePosterior
from backends.jax.pathwise import decaying
from environments import get_environment
from opeb_cli.config import Config


def make(config: Config) -> Algorithm:
    """EB for ``config``'s environment as pure functions."""
    env = get_environment(config.env)
    eb = config.eb
    policy = common.Policy.of(config, env)
    posterior = StatePosterior.of(config, env, eb.posterior_hidden)
    n_theta = policy.n_theta
    n_copies = n_theta + 1
    policy_opt = optax.adam(decaying(config, config.policy.lr, 1))
    side_opt = optax.adam(decaying(config, config.skill_side.lr, 1))
    posterior_opt = optax.adam(eb.posterior_lr)
    scales = jnp.concatenate(
        [jnp.full((n_theta,), eb.noise), jnp.full((1,), config.skill_side.noise)]
    )
    per_candidate = eb.skills_per_candidate

    def bound(nets, s_n, u, log_side, obs_stats):
        """``I^V`` of one skillset on its rollouts ``(u, s_n)``."""
        h_z = core.skill_entropy(env.skill_dim, jnp.exp(log_side))
        return h_z + jnp.mean(posterior.log_prob(nets, s_n, u, obs_stats, None))

    def init(key):
        k_theta, k_post, k_u, k_env = jax.random.split(key, 4)
        theta = policy.init(k_theta, config.policy.init_scale)
        log_side = jnp.asarray(np.log(config.skill_side.initial), jnp.float32)
        nets = posterior.init(k_post)
        _, z = common.skills(k_u, eb.shared_skills, env.skill_dim, log_side)
        s_n = common.execute(env, policy.actions(theta, z), k_env)
        state = {
            "theta": theta,
            "log_side": log_side,
            "nets": nets,
            "obs_stats": common.observation_stats(s_n),
            "policy_opt": policy_opt.init(theta),
            "side_opt": side_opt.init(log_side),
            "posterior_opt": posterior_opt.init(nets),
            "kappa": jnp.zeros((n_copies, 3), jnp.float32),
        }
        return state, eb.shared_skills

    def candidate(theta, log_side, index, eps):
        is_side = index == n_theta
        theta_c = theta.at[jnp.minimum(index, n_theta - 1)].add(
            jnp.where(is_side, 0.0, eb.noise * eps)
        )
        return theta_c, log_side + jnp.where(is_side, config.skill_side.noise * eps, 0.0)

    def copy_step(kappa, index, key, theta, log_side, nets, obs_stats):
        k_eps, k_u, k_env, k_fit = jax.random.split(key, 4)
        eps = jax.random.normal(k_eps, ())
        u = jax.random.uniform(k_u, (per_candidate, env.skill_dim)) - 0.5

        def score(e):
            th, ls = candidate(theta, log_side, index, e)
            a = policy.actions(th, jnp.exp(ls) * u)
            s_n = common.execute(env, a, k_env)
            fitted = nets
            if eb.candidate_steps > 0:
                fitted, _, _ = posterior.fit(
                    posterior_opt,
                    nets,
                    posterior_opt.init(nets),
                    s_n,
                    u,
                    obs_stats,
                    k_fit,
                    eb.candidate_steps,
                )
            return bound(fitted, s_n, u, ls, obs_stats), common.all_finite(a)

        pair = jnp.stack([eps, -eps])
        rewards, finite = jax.vmap(score)(pair)
        features = jnp.stack([jnp.ones_like(pair), pair, pair**2], axis=-1)
        residual = features @ kappa - rewards
        kappa = kappa - eb.critic_lr * (features.T @ residual) / 2.0
        slope = (rewards[0] - rewards[1]) / (2.0 * eps)
        return kappa, {"reward": jnp.mean(rewards), "slope": slope, "finite": jnp.min(finite)}

    def update(state, key):
        k_u, k_env, k_fit, k_copies = jax.random.split(key, 4)
        theta, log_side, obs_stats = state["theta"], state["log_side"], state["obs_stats"]
        u, z = common.skills(k_u, eb.shared_skills, env.skill_dim, log_side)
        a = policy.actions(theta, z)
        s_n = common.execute(env, a, k_env)
        nets, posterior_state, fit_loss = posterior.fit(
            posterior_opt,
            state["nets"],
            state["posterior_opt"],
            s_n,
            u,
            obs_stats,
            k_fit,
            eb.shared_steps,
        )
        kappa, copies = jax.vmap(copy_step, in_axes=(0, 0, 0, None, None, None, None))(
            state["kappa"],
            jnp.arange(n_copies),
            jax.random.split(k_copies, n_copies),
            theta,
            log_side,
            nets,
            obs_stats,
        )
        gradient = kappa[:, 1] / scales
        g_theta, g_side = gradient[:n_theta], gradient[n_theta]
        new_state = steps.descend_skillset(
            config,
            policy_opt,
            side_opt,
            {**state, "nets": nets, "posterior_opt": posterior_state, "kappa": kappa},
            -g_theta,
            -g_side,
        )
        metrics = {
            "reward": bound(nets, s_n, u, log_side, obs_stats),
            "posterior_loss": fit_loss,
            "candidate_reward": jnp.mean(copies["reward"]),
            "slope_abs_mean": jnp.mean(jnp.abs(copies["slope"])),
            "grad_norm_theta": jnp.linalg.norm(g_theta),
            "grad_log_side": g_side,
            "actions_finite": jnp.minimum(common.all_finite(a), jnp.min(copies["finite"])),
        }
        return new_state, metrics

    skills = eb.shared_skills + n_copies * 2 * per_candidate
    return Algorithm(init=init, update=update, skills_per_update=skills, n_theta=n_theta)
