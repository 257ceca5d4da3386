"""The ``per-parameter`` estimator: the paper's parameter-specific copies (appendix D).

Copy ``i`` (one per policy parameter ``theta_i``, plus one for the skill side ``log l``) owns its
own latent model ``eta_i``, abstraction ``alpha_i``, posterior ``phi_i``, KL critic ``gamma_i``
and inner critic ``kappa_i``. It scores candidates ``theta~ = theta + noise * eps * e_i`` (the
greedy ``theta`` with entry ``i`` moved; for the last copy, ``log l~ = log l + side noise * eps``),
and its networks see the normalised perturbation ``eps`` as their candidate feature. All copies
are stacked on one leading axis and ``jax.vmap``-ed; the whole update is one jitted function.
On image tasks the copies share the shared abstraction's image encoder, held fixed while they
fine-tune: the replay buffer's images are encoded once per update (:func:`copy_inputs`) and each
copy's abstraction head reads those features, instead of every copy encoding every image of its
batches.
With several devices the copies axis is laid over a one-axis mesh (:mod:`backends.jax.sharding`).

Per update:
1. the shared reward functions take ``reward.inner_steps`` Eq.-7 steps at the current skillset;
2. every copy starts from them (its ``eps`` input weights at zero) and takes
   ``per_parameter.inner_steps`` steps on its own antithetic candidate pairs ``+eps, -eps``,
   which share skills and latent noise (common random numbers);
3. each step's candidate rewards ``R(s0, l~, theta~)`` train the copy's inner critic
   ``Q_kappa_i(eps) = k0 + k1 eps + k2 eps^2`` by SGD (in an antithetic pair the level and the
   curvature cancel, so ``k1`` sees only ``R(+eps) - R(-eps)``);
4. the inner actor ascends ``J(lambda) = sum_i Q_kappa_i``: ``dJ/dtheta_i = k1_i / noise`` (Eq. 15),
   and the outer actor ascends the skill-side copy's critic ``Q_nu`` the same way.

The skillset's autodiff gradient (the ``pathwise`` estimate, shared networks) is computed beside
it for diagnostics only: the cosine between the two says whether the copies find the direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from backends.core import count_parameters
from backends.jax import objective, sharding, steps
from backends.jax.networks import CANDIDATE_FEATURES, ENCODER, ENCODERS
from backends.jax.pathwise import decaying
from opeb_cli.config import Config


def _policy_optimiser(config: Config) -> optax.GradientTransformation:
    lr = decaying(config, config.policy.lr, 1)
    if config.policy.optimizer == "sgd":
        return optax.sgd(lr)
    return optax.adam(lr, b1=config.policy.adam_beta1)


def copy_inputs(problem, state: dict) -> tuple[dict, dict, tuple[jax.Array, jax.Array]]:
    """What the copies fine-tune from: the shared networks, the replay buffer, ``s_n``'s scaling.

    Without an image encoder these are the state's own. With one, the copies get the networks
    without it, a buffer whose ``s_n`` are the shared encoder's features of the buffer's images
    (standardised and encoded once, without gradient), and the identity scaling.
    """
    nets, buffer, obs_stats = state["nets"], state["replay"], state["obs_stats"]
    if ENCODER not in nets:
        return nets, buffer, obs_stats
    features = jax.lax.stop_gradient(
        objective.abstraction_inputs(problem, nets, buffer["s_n"], obs_stats)
    )
    width = features.shape[-1]
    heads = {name: layers for name, layers in nets.items() if name not in ENCODERS}
    identity = (jnp.zeros(width, features.dtype), jnp.ones(width, features.dtype))
    return heads, {**buffer, "s_n": features}, identity


def make_update(problem, config: Config, mesh: sharding.CopiesMesh | None = None):
    """The jitted per-parameter update ``(state, key) -> (state, metrics)`` and its init.

    With ``mesh``, the copies are spread over its devices (:mod:`backends.jax.sharding`) and the
    update takes and returns a state replicated on all of them.
    """
    pp = config.per_parameter
    n_theta = count_parameters(problem.policy_sizes)
    n_copies = n_theta + 1
    batch, latent_dim, skill_dim = pp.batch, config.reward.latent_dim, problem.skill_dim
    optimiser = optax.adam(config.reward.lr)
    kl_optimiser = optax.adam(config.reward.kl_critic_lr)
    copy_rule = optax.sgd if pp.copy_optimizer == "sgd" else optax.adam
    copy_optimiser = copy_rule(pp.copy_lr)
    copy_kl_optimiser = copy_rule(pp.copy_lr)
    policy_opt = _policy_optimiser(config)
    side_opt = optax.adam(decaying(config, config.skill_side.lr, 1))
    shared_round = steps.make_reward_round(
        problem, config, optimiser, kl_optimiser, config.reward.inner_steps
    )
    scales = jnp.concatenate(
        [jnp.full((n_theta,), pp.noise), jnp.full((1,), config.skill_side.noise)]
    )

    def candidate(theta, log_side, index, eps):
        is_side = index == n_theta
        theta_c = theta.at[jnp.minimum(index, n_theta - 1)].add(
            jnp.where(is_side, 0.0, pp.noise * eps)
        )
        return theta_c, log_side + jnp.where(is_side, config.skill_side.noise * eps, 0.0)

    def copy_step(nets, opt_state, kappa, index, key, theta, log_side, buffer, obs_stats):
        k_eps, k_u, k_e, k_r, k_n, k_kr, k_kn = jax.random.split(key, 7)
        eps = jax.random.normal(k_eps, (pp.candidates,))
        eps_all = jnp.concatenate([eps, -eps])
        u = jax.random.uniform(k_u, (batch, skill_dim)) - 0.5
        latent_noise = jax.random.normal(k_e, (batch, latent_dim))
        a_r, s_r = problem.draw_replay(buffer, k_r, (batch,))
        kl_noise = jax.random.normal(k_n, (batch, latent_dim))
        trainable, kl_layers = steps.split_nets(nets)

        def candidate_terms(params, e):
            th, ls = candidate(theta, log_side, index, e)
            cand = jnp.reshape(e, (CANDIDATE_FEATURES,))
            full = {**params, "kl_critic": kl_layers}
            return objective.candidate_loss_and_reward(
                problem, full, th, ls, u, latent_noise, a_r, s_r, obs_stats, kl_noise, cand
            )

        def loss(params):
            losses, rewards = jax.vmap(lambda e: candidate_terms(params, e))(eps_all)
            return jnp.mean(losses), rewards

        (_, rewards), grads = jax.value_and_grad(loss, has_aux=True)(trainable)
        reward_opt, kl_opt = opt_state
        updates, reward_opt = copy_optimiser.update(grads, reward_opt, trainable)
        trainable = optax.apply_updates(trainable, updates)

        kl_layers, kl_opt, _ = steps.kl_critic_step(
            problem,
            copy_kl_optimiser,
            trainable,
            kl_layers,
            kl_opt,
            (k_kr, k_kn),
            buffer,
            obs_stats,
            jnp.reshape(eps[0], (CANDIDATE_FEATURES,)),
            batch,
            latent_dim,
        )

        rewards = jax.lax.stop_gradient(rewards)
        features = jnp.stack([jnp.ones_like(eps_all), eps_all, eps_all**2], axis=-1)
        residual = features @ kappa - rewards
        kappa = kappa - pp.critic_lr * (features.T @ residual) / eps_all.shape[0]
        slope = jnp.mean((rewards[: pp.candidates] - rewards[pp.candidates :]) / (2.0 * eps))
        nets = {**trainable, "kl_critic": kl_layers}
        return nets, (reward_opt, kl_opt), kappa, {"reward": jnp.mean(rewards), "slope": slope}

    devices = 1 if mesh is None else mesh.size
    n_padded = sharding.padded(n_copies, devices)

    def copies_block(kappa, indices, keys, shared, theta, log_side, buffer, obs_stats):
        """A block of copies (all of them on one device), every inner step: ``kappa``
        ``[block, 3]`` and per-copy metrics ``[block, steps]``."""
        block = indices.shape[0]
        nets = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (block, *x.shape)), shared)
        opt_state = jax.vmap(
            lambda n: steps.init_reward_opt_state(copy_optimiser, copy_kl_optimiser, n)
        )(nets)

        def inner(carry, copy_keys):
            nets, opt_state, kappa = carry
            nets, opt_state, kappa, metrics = jax.vmap(
                copy_step, in_axes=(0, 0, 0, 0, 0, None, None, None, None)
            )(nets, opt_state, kappa, indices, copy_keys, theta, log_side, buffer, obs_stats)
            return (nets, opt_state, kappa), metrics

        (_, _, kappa), metrics = jax.lax.scan(
            inner, (nets, opt_state, kappa), jnp.swapaxes(keys, 0, 1)
        )
        return kappa, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), metrics)

    run_copies = copies_block if mesh is None else mesh.over_copies(copies_block, copy_args=3)

    def copies_round(state, key):
        step_keys = jax.random.split(key, pp.inner_steps)
        # [copies, steps, key]: copy i's key at each inner step, as the unsharded scan drew it.
        keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, n_copies))(step_keys), 0, 1)
        nets, buffer, obs_stats = copy_inputs(problem, state)
        kappa, metrics = run_copies(
            sharding.pad_copies(state["kappa"], n_padded),
            jnp.arange(n_padded),
            sharding.pad_copies(keys, n_padded),
            nets,
            state["theta"],
            state["log_side"],
            buffer,
            obs_stats,
        )
        # Padded copies end here: only the first n_copies are read.
        metrics = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x[:n_copies], 0, 1), metrics)
        return {**state, "kappa": kappa[:n_copies]}, metrics

    def pathwise_gradient(state, key):
        k_u, k_e = jax.random.split(key)
        u = jax.random.uniform(k_u, (config.reward.batch, skill_dim)) - 0.5
        latent_noise = jax.random.normal(k_e, (config.reward.batch, latent_dim))
        cand = jnp.zeros((CANDIDATE_FEATURES,))
        return jax.grad(
            lambda th: objective.skillset_reward(
                problem, state["nets"], th, state["log_side"], u, latent_noise, cand
            )["reward"]
        )(state["theta"])

    def update(state, key):
        k_shared, k_copies, k_path, k_report = jax.random.split(key, 4)
        state, shared_metrics = shared_round(state, k_shared)
        state, copy_metrics = copies_round(state, k_copies)
        gradient = state["kappa"][:, 1] / scales
        g_theta, g_side = gradient[:n_theta], gradient[n_theta]
        reference = pathwise_gradient(state, k_path)
        cosine = jnp.dot(g_theta, reference) / (
            jnp.linalg.norm(g_theta) * jnp.linalg.norm(reference) + 1e-12
        )
        new_state = steps.descend_skillset(config, policy_opt, side_opt, state, -g_theta, -g_side)
        slopes = copy_metrics["slope"][:, :n_theta]
        snr = jnp.abs(jnp.mean(slopes, axis=0)) / (
            jnp.std(slopes, axis=0) / jnp.sqrt(slopes.shape[0]) + 1e-12
        )
        k_u, k_e = jax.random.split(k_report)
        reward_terms = objective.skillset_reward(
            problem,
            new_state["nets"],
            new_state["theta"],
            new_state["log_side"],
            jax.random.uniform(k_u, (config.reward.batch, skill_dim)) - 0.5,
            jax.random.normal(k_e, (config.reward.batch, latent_dim)),
            jnp.zeros((CANDIDATE_FEATURES,)),
        )
        metrics = {
            **shared_metrics,
            **reward_terms,
            "candidate_reward": jnp.mean(copy_metrics["reward"]),
            "gradient_cosine_vs_pathwise": cosine,
            "critic_slope_snr_median": jnp.median(snr),
            "grad_norm_theta": jnp.linalg.norm(g_theta),
            "grad_log_side": g_side,
        }
        return new_state, metrics

    def init_opt(nets, theta, log_side):
        return {
            "reward_opt": steps.init_reward_opt_state(optimiser, kl_optimiser, nets),
            "policy_opt": policy_opt.init(theta),
            "side_opt": side_opt.init(log_side),
            "kappa": jnp.zeros((n_copies, 3), jnp.float32),
        }

    if mesh is None:
        return jax.jit(update), init_opt
    return jax.jit(update, out_shardings=mesh.replicated), init_opt
