"""The ``paper`` estimator: OPEB's nested bandit actor-critics as appendices C and D write them.

What it adds to the learner state (all of it in the checkpoint, all of it persisting across
updates):

- ``lambda``: the inner actor ``f_lambda(s0, l) = base + slope (log l - log l_0)``, a linear network
  of ``log l`` (``l_0`` is ``skill_side.initial``; with one start state ``s0`` is a constant);
  ``theta`` is kept equal to ``f_lambda(s0, l)`` at the current ``l`` (what phase 1 executes);
- ``log_side``: the outer actor ``f_psi(s0)``; with one start state its output is a free scalar;
- ``copies`` / ``copies_opt``: one set of ``p_eta``, ``p_alpha``, ``q_phi``, ``Q_KL`` per policy
  parameter (stacked on a leading axis), with their Adam states, trained with Eq. 7 on their own
  candidates ``(l~, theta~_i)``: ``log l~ = log l + skill_side.noise * vl`` and
  ``theta~ = f_lambda(s0, l~) + paper.noise * vx * e_i``. A copy is parameter-specific by what
  it is trained on; its candidate-feature input stays zero (fed ``vx``, a copy's fit to each
  step's skills moved its candidates' contrasts: the cosine with its own autodiff gradient fell
  from about 0.4 to 0.1 by update 100 on four-rooms, measured);
- ``kappa`` ``[n_theta, 6]``: the inner critics ``Q_kappa_i(s0, l~, theta~_i)``, quadratics of the
  noisy parameter and the noisy log side (:func:`backends.core.inner_critic_features`), trained by
  normalised LMS on the candidates' rewards (Eq. 14 targets);
- ``nu`` ``[3]``: the outer critic ``Q_nu(s0, l~)``, a quadratic of the log side, trained toward
  the inner critics' value at ``f_lambda(s0, l~)``.

The inner critics' ``vx`` is a candidate's offset from the inner actor's output at its own side,
``(theta~_i - f_lambda(s0, l~)_i) / paper.noise``, and ``vl`` its log side's offset from the current
one; they are re-centred (:func:`backends.core.recentre_inner_critic`) whenever the actors move,
so each stays one persistent function. Per update:

1. the shared reward functions take ``reward.inner_steps`` Eq.-7 steps (they give the autodiff
   reference gradient, the on-policy KL check and the checkpoint's ``reward.*``);
2. every copy takes ``paper.inner_steps`` steps; each scores an antithetic block of candidates
   (``+-vx`` x ``+-vl``, sharing skills and latent noise) with its own networks, trains its inner
   critic on those rewards and its networks on Eq. 7 at those candidates;
3. the inner actor ascends ``J(lambda) = sum_i Q_kappa_i(s0, l, f_lambda(s0, l)_i)``, averaged over
   ``l`` and ``log l +- skill_side.noise`` so the slope on ``log l`` is learned too;
4. ``Q_nu`` takes ``paper.outer_steps`` steps toward
   ``mean_i Q_kappa_i(s0, l~, f_lambda(s0, l~)_i)`` (the mean, so it is on the reward's scale),
   and the outer actor ascends ``Q_nu``.

Diagnostics beside it: the autodiff gradient of the shared reward (``pathwise``) and of each copy's
own reward in its own parameter (forward-mode), and their cosines with the critics' gradient.
With several devices the copies axis is laid over a one-axis mesh (:mod:`backends.jax.sharding`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from backends import core
from backends.core import count_parameters
from backends.jax import objective, sharding, steps
from backends.jax.networks import CANDIDATE_FEATURES, ENCODERS
from backends.jax.pathwise import decaying
from backends.jax.per_parameter import _policy_optimiser, copy_inputs
from opeb_cli.config import Config

EPS_CLIP = 3.0  # the candidates' normalised noise is clipped to +-3 (keeps features bounded)


def copy_heads(nets: dict) -> dict:
    """The networks a persistent copy owns: the shared ones without the image encoder."""
    return {name: layers for name, layers in nets.items() if name not in ENCODERS}


def cosine(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.dot(a, b) / (jnp.linalg.norm(a) * jnp.linalg.norm(b) + 1e-12)


def make_update(problem, config: Config, mesh: sharding.CopiesMesh | None = None):
    """The jitted paper update ``(state, key) -> (state, metrics)`` and its state's init."""
    pc = config.paper
    n_theta = count_parameters(problem.policy_sizes)
    batch, latent_dim, skill_dim = pc.batch, config.reward.latent_dim, problem.skill_dim
    sigma, sigma_l = pc.noise, config.skill_side.noise
    learn_side = config.skill_side.learn and sigma_l > 0
    log_ref = math.log(config.skill_side.initial)
    sign_rows = [[1, 1], [1, -1], [-1, 1], [-1, -1]] if learn_side else [[1, 0], [-1, 0]]
    signs = jnp.asarray(sign_rows, jnp.float32)
    optimiser = optax.adam(config.reward.lr)
    kl_optimiser = optax.adam(config.reward.kl_critic_lr)
    copy_optimiser = optax.adam(pc.copy_lr)
    copy_kl_optimiser = optax.adam(pc.copy_lr)
    policy_opt = _policy_optimiser(config)
    side_opt = optax.adam(decaying(config, config.skill_side.lr, 1))
    shared_round = steps.make_reward_round(
        problem, config, optimiser, kl_optimiser, config.reward.inner_steps
    )

    def f_lambda(lam, log_side):
        return core.inner_actor(lam["base"], lam["slope"], log_side, log_ref)

    def copy_step(nets, opt_state, kappa, index, key, lam, log_side, buffer, obs_stats):
        k_eps, k_u, k_e, k_r, k_n, k_kr, k_kn = jax.random.split(key, 7)
        e = jnp.clip(jax.random.normal(k_eps, (pc.candidates, 1, 2)), -EPS_CLIP, EPS_CLIP)
        v = jnp.reshape(signs[None] * e, (-1, 2))
        vx, vl = v[:, 0], v[:, 1]
        ls = log_side + sigma_l * vl
        th = f_lambda(lam, ls[:, None]) + sigma * vx[:, None] * jax.nn.one_hot(index, n_theta)
        u = jax.random.uniform(k_u, (batch, skill_dim)) - 0.5
        latent_noise = jax.random.normal(k_e, (batch, latent_dim))
        a_r, s_r = problem.draw_replay(buffer, k_r, (batch,))
        kl_noise = jax.random.normal(k_n, (batch, latent_dim))
        trainable, kl_layers = steps.split_nets(nets)
        cand = jnp.zeros((CANDIDATE_FEATURES,))  # a copy is parameter-specific by its data

        def candidate_terms(params, th_c, ls_c):
            full = {**params, "kl_critic": kl_layers}
            return objective.candidate_loss_and_reward(
                problem, full, th_c, ls_c, u, latent_noise, a_r, s_r, obs_stats, kl_noise, cand
            )

        def loss(params):
            losses, rewards = jax.vmap(lambda t, s: candidate_terms(params, t, s))(th, ls)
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
            cand,
            batch,
            latent_dim,
        )
        rewards = jax.lax.stop_gradient(rewards)
        features = core.inner_critic_features(vx, vl)
        kappa = core.nlms_step(kappa, features, rewards, pc.critic_lr)
        # The block's own least-squares slope in vx: the level and the l-terms cancel in it.
        slope = jnp.sum(vx * rewards) / jnp.sum(vx * vx)
        nets = {**trainable, "kl_critic": kl_layers}
        return nets, (reward_opt, kl_opt), kappa, {"reward": jnp.mean(rewards), "slope": slope}

    def own_gradient(nets, index, key, theta, log_side):
        """d R_i / d theta_i at the greedy skillset with copy ``index``'s own networks."""
        k_u, k_e = jax.random.split(key)
        u = jax.random.uniform(k_u, (config.reward.batch, skill_dim)) - 0.5
        latent_noise = jax.random.normal(k_e, (config.reward.batch, latent_dim))
        cand = jnp.zeros((CANDIDATE_FEATURES,))

        def reward_of(th):
            return objective.skillset_reward(problem, nets, th, log_side, u, latent_noise, cand)[
                "reward"
            ]

        _, tangent = jax.jvp(reward_of, (theta,), (jax.nn.one_hot(index, n_theta),))
        return tangent

    devices = 1 if mesh is None else mesh.size
    n_padded = sharding.padded(n_theta, devices)

    def copies_block(
        copies, copies_opt, kappa, indices, keys, lam, log_side, buffer, obs_stats, ref_key
    ):
        """A block of copies (all of them on one device), every inner step, then each copy's
        own autodiff slope: copies, their optimiser states, ``kappa`` and metrics per copy."""

        def inner(carry, step_keys):
            nets, opt_state, kappa = carry
            nets, opt_state, kappa, metrics = jax.vmap(
                copy_step, in_axes=(0, 0, 0, 0, 0, None, None, None, None)
            )(nets, opt_state, kappa, indices, step_keys, lam, log_side, buffer, obs_stats)
            return (nets, opt_state, kappa), metrics

        (copies, copies_opt, kappa), metrics = jax.lax.scan(
            inner, (copies, copies_opt, kappa), jnp.swapaxes(keys, 0, 1)
        )
        theta = f_lambda(lam, log_side)
        reference = jax.vmap(own_gradient, in_axes=(0, 0, None, None, None))(
            copies, indices, ref_key, theta, log_side
        )
        metrics = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), metrics)
        return copies, copies_opt, kappa, metrics, reference

    run_copies = copies_block if mesh is None else mesh.over_copies(copies_block, copy_args=5)

    def copies_round(state, key, ref_key):
        step_keys = jax.random.split(key, pc.inner_steps)
        keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, n_theta))(step_keys), 0, 1)
        _, buffer, obs_stats = copy_inputs(problem, state)
        if pc.copies == "rebuilt":  # the ablation: every update starts each copy afresh
            state = {**state, **fresh_copies(state["nets"])}
        copies, copies_opt, kappa, metrics, reference = run_copies(
            sharding.pad_copies(state["copies"], n_padded),
            sharding.pad_copies(state["copies_opt"], n_padded),
            sharding.pad_copies(state["kappa"], n_padded),
            jnp.arange(n_padded),
            sharding.pad_copies(keys, n_padded),
            state["lambda"],
            state["log_side"],
            buffer,
            obs_stats,
            ref_key,
        )
        first = lambda tree: jax.tree_util.tree_map(lambda x: x[:n_theta], tree)  # noqa: E731
        state = {
            **state,
            "copies": first(copies),
            "copies_opt": first(copies_opt),
            "kappa": kappa[:n_theta],
        }
        metrics = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x[:n_theta], 0, 1), metrics)
        return state, metrics, reference[:n_theta]

    def inner_values(lam, kappa, centre_lam, centre_log, log_side):
        """``Q_kappa_i(s0, l~, f_lambda(s0, l~)_i)`` for every copy ``i`` ``[n_theta]``, in the
        critics' frame: the offset from the current inner actor's output at the same ``l~``."""
        vx = (f_lambda(lam, log_side) - f_lambda(centre_lam, log_side)) / sigma
        vl = (log_side - centre_log) / sigma_l if learn_side else 0.0
        features = core.inner_critic_features(vx, jnp.broadcast_to(vl, vx.shape))
        return jnp.sum(features * kappa, axis=-1)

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

    def outer_round(state, key, lam, kappa):
        """``Q_nu`` fitted toward the inner critics' mean value at ``f_lambda(s0, l~)``."""
        log_side = state["log_side"]
        draws = jnp.clip(
            jax.random.normal(key, (pc.outer_steps, pc.outer_candidates)), -EPS_CLIP, EPS_CLIP
        )

        def fit(nu, e):
            vl = jnp.concatenate([e, -e])
            targets = jax.vmap(
                lambda v: jnp.mean(
                    inner_values(lam, kappa, lam, log_side, log_side + sigma_l * v)
                )
            )(vl)
            nu = core.nlms_step(nu, core.outer_critic_features(vl), targets, pc.outer_critic_lr)
            return nu, jnp.mean(targets)

        return jax.lax.scan(fit, state["nu"], draws)

    def update(state, key):
        k_shared, k_copies, k_ref, k_path, k_outer, k_report = jax.random.split(key, 6)
        state, shared_metrics = shared_round(state, k_shared)
        state, copy_metrics, own_reference = copies_round(state, k_copies, k_ref)
        lam, log_side, theta, kappa = (
            state["lambda"],
            state["log_side"],
            state["theta"],
            state["kappa"],
        )
        reference = pathwise_gradient(state, k_path)

        # Inner actor: ascend J(lambda), averaged over l and log l +- side noise.
        actor_sides = log_side + (sigma_l * jnp.asarray([-1.0, 0.0, 1.0]) if learn_side else 0.0)

        centre = lam  # the critics' frame: the current inner actor

        def objective_j(lam_):
            values = jax.vmap(lambda ls: inner_values(lam_, kappa, centre, log_side, ls))(
                jnp.atleast_1d(actor_sides)
            )
            return jnp.mean(jnp.sum(values, axis=-1))

        g_lam = jax.grad(objective_j)(lam)
        g_theta = g_lam["base"]  # the estimate of dR/dtheta the inner actor follows
        if not pc.l_conditioned:
            g_lam = {**g_lam, "slope": jnp.zeros_like(g_lam["slope"])}
        leaves, tree = jax.tree_util.tree_flatten(g_lam)
        g_lam = jax.tree_util.tree_unflatten(
            tree, core.clip_to_norm(leaves, config.policy.max_grad_norm)
        )
        neg = jax.tree_util.tree_map(jnp.negative, g_lam)
        updates, policy_state = policy_opt.update(neg, state["policy_opt"], lam)
        lam = optax.apply_updates(lam, updates)
        theta_mid = f_lambda(lam, log_side)
        per_vl = (lam["slope"] - centre["slope"]) * (sigma_l / sigma)
        kappa = core.recentre_inner_critic(kappa, (theta_mid - theta) / sigma, 0.0, per_vl)

        # Outer critic and actor.
        nu, side_state, new_log_side = state["nu"], state["side_opt"], log_side
        outer_target = jnp.mean(inner_values(lam, kappa, lam, log_side, log_side))
        g_side = jnp.zeros(())
        if learn_side:
            if pc.outer_critic:
                nu, targets = outer_round(state, k_outer, lam, kappa)
                outer_target = jnp.mean(targets)
                g_side = nu[1] / sigma_l
            else:  # the ablation: the inner critics' mean slope in log l~, at theta_mid
                g_side = jnp.mean(kappa[:, 2]) / sigma_l
            side_updates, side_state = side_opt.update(-g_side, side_state, log_side)
            new_log_side = jnp.clip(
                log_side + side_updates,
                math.log(config.skill_side.minimum),
                math.log(config.skill_side.maximum),
            )
            dl = (new_log_side - log_side) / sigma_l
            nu = core.recentre_outer_critic(nu, dl)
        else:
            dl = jnp.zeros(())
        new_theta = f_lambda(lam, new_log_side)
        # in the critics' frame a move of l alone moves only vl: theta follows f_lambda(l~)
        kappa = core.recentre_inner_critic(kappa, 0.0, dl)
        new_state = {
            **state,
            "lambda": lam,
            "theta": new_theta,
            "log_side": new_log_side,
            "policy_opt": policy_state,
            "side_opt": side_state,
            "kappa": kappa,
            "nu": nu,
        }

        slopes = copy_metrics["slope"]
        snr = jnp.abs(jnp.mean(slopes, axis=0)) / (
            jnp.std(slopes, axis=0) / jnp.sqrt(slopes.shape[0]) + 1e-12
        )
        k_u, k_e = jax.random.split(k_report)
        reward_terms = objective.skillset_reward(
            problem,
            new_state["nets"],
            new_theta,
            new_log_side,
            jax.random.uniform(k_u, (config.reward.batch, skill_dim)) - 0.5,
            jax.random.normal(k_e, (config.reward.batch, latent_dim)),
            jnp.zeros((CANDIDATE_FEATURES,)),
        )
        metrics = {
            **shared_metrics,
            **reward_terms,
            "candidate_reward": jnp.mean(copy_metrics["reward"]),
            "gradient_cosine_vs_pathwise": cosine(g_theta, reference),
            "gradient_cosine_vs_copies": cosine(g_theta, own_reference),
            "critic_slope_snr_median": jnp.median(snr),
            "grad_norm_theta": jnp.linalg.norm(g_theta),
            "grad_log_side": g_side,
            "outer_critic_target": outer_target,
            "inner_actor_slope_norm": jnp.linalg.norm(lam["slope"]),
        }
        return new_state, metrics

    def fresh_copies(nets):
        """Every copy equal to the shared networks (without the encoder), Adam states fresh."""
        heads = copy_heads(nets)
        copies = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n_theta, *x.shape)), heads)
        copies_opt = jax.vmap(
            lambda n: steps.init_reward_opt_state(copy_optimiser, copy_kl_optimiser, n)
        )(copies)
        return {"copies": copies, "copies_opt": copies_opt}

    def init_opt(nets, theta, log_side):
        lam = {"base": theta, "slope": jnp.zeros_like(theta)}
        return {
            "reward_opt": steps.init_reward_opt_state(optimiser, kl_optimiser, nets),
            "lambda": lam,
            "policy_opt": policy_opt.init(lam),
            "side_opt": side_opt.init(log_side),
            **fresh_copies(nets),
            "kappa": jnp.zeros((n_theta, core.INNER_CRITIC_FEATURES), jnp.float32),
            "nu": jnp.zeros((core.OUTER_CRITIC_FEATURES,), jnp.float32),
        }

    if mesh is None:
        return jax.jit(update), init_opt
    return jax.jit(update, out_shardings=mesh.replicated), init_opt
