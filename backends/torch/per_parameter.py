"""The ``per-parameter`` estimator in torch: the paper's parameter-specific copies (appendix D).

Copy ``i`` (one per policy parameter ``theta_i``, plus one for the skill side ``log l``) owns its
own latent model ``eta_i``, abstraction ``alpha_i``, posterior ``phi_i``, KL critic ``gamma_i``
and inner critic ``kappa_i``; it scores candidates ``theta~ = theta + noise * eps * e_i`` (for the
last copy, ``log l~ = log l + side noise * eps``) and its networks see ``eps`` as their candidate
feature. The recipe is the one of ``backends/jax/per_parameter.py``:

1. the shared reward functions take ``reward.inner_steps`` Eq.-7 steps at the current skillset;
2. every copy starts from them and takes ``per_parameter.inner_steps`` steps on its own
   antithetic candidate pairs ``+eps, -eps`` (common skills and latent noise for the pair);
3. each step's candidate rewards train the copy's inner critic
   ``Q_kappa_i(eps) = k0 + k1 eps + k2 eps^2`` by SGD;
4. ``theta`` and ``log l`` ascend ``dJ/dtheta_i = k1_i / noise`` (Eq. 15).

Vectorisation: the copies are stacked on a leading axis (weights ``[copies, in, out]``) and the
step is batched matmuls over it. Each copy's candidates are folded into its rows (the candidate
feature and the skill side vary per row), so no weight is broadcast-copied. One gradient of the
sum of the copies' losses gives every copy its own gradient, and the optimisers are elementwise,
so copies stay independent. :class:`CopyStep` is written for any leading axes, so the same
function also runs for one copy under ``torch.func.vmap``; batched matmuls measured faster
(``benchmarks/backends.py --vmap``), so the learner uses them.

On image tasks the copies share the shared abstraction's image encoder, held fixed while they
fine-tune (:func:`copy_inputs`, as in the JAX backend): the buffer's images are encoded once per
update and each copy's abstraction head reads the features.

Over several ``torchrun`` ranks each computes a contiguous block of the copies and an all-gather
joins their inner critics (:mod:`backends.torch.distributed`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from backends.core import count_parameters
from backends.torch import draws as draw_lib
from backends.torch import networks, objective, optim, runtime, steps
from backends.torch.distributed import Ranks
from backends.torch.networks import (
    CANDIDATE_FEATURES,
    ENCODER,
    ENCODERS,
    from_numpy,
    to_numpy,
)
from backends.torch.objective import Problem
from backends.torch.state import State
from opeb_cli.config import Config


def copy_names(nets: dict) -> tuple[str, ...]:
    """The networks every copy owns and fine-tunes: Eq. 7's, less the shared image encoders."""
    return tuple(name for name in networks.trainable_names(nets) if name not in ENCODERS)


def copy_inputs(problem: Problem, state: State):
    """The replay ``s_n`` and their scaling as the copies read them.

    Without an image encoder these are the buffer's observations and the state's scaling. With
    one, they are the shared encoder's features of the buffer's images (standardised and encoded
    once, without gradient) and the identity scaling.
    """
    s_n, obs_stats = state.replay.s_n, state.obs_stats
    if ENCODER not in state.nets:
        return s_n, obs_stats
    with torch.no_grad():
        features = objective.abstraction_inputs(problem, state.nets, s_n, obs_stats)
    width = features.shape[-1]
    identity = (
        torch.zeros(width, dtype=features.dtype, device=features.device),
        torch.ones(width, dtype=features.dtype, device=features.device),
    )
    return features, identity


@dataclass(frozen=True)
class CopyStep:
    """One fine-tuning step of parameter-specific copies and of their inner critics (pure).

    Inputs carry any leading copy axes ``lead``: ``params`` / ``kl_params`` are the copies'
    networks flattened, ``kappa`` ``[*lead, 3]``, ``direction`` ``[*lead, n_theta]`` (how far
    ``theta~`` moves per unit ``eps``), ``side_direction`` ``[*lead]`` (the same for ``log l~``).
    """

    problem: Problem
    depths: dict[str, int]
    kl_depth: int
    rule: str
    schedule: optim.Schedule
    critic_lr: float
    foreach: bool = True

    def __call__(self, params, kl_params, opt, kl_opt, kappa, direction, side_direction, theta,
                 log_side, replay_a, replay_s_n, obs_stats, draws):
        problem = self.problem
        eps = draws["eps"]
        lead, batch = eps.shape[:-1], draws["u"].shape[-2]
        eps_all = torch.cat([eps, -eps], -1)
        pairs = eps_all.shape[-1]
        rows = pairs * batch

        def per_row(x: torch.Tensor) -> torch.Tensor:
            """``[*lead, batch, k]`` repeated for every candidate: ``[*lead, rows, k]``."""
            x = x.unsqueeze(-3).expand(*lead, pairs, batch, x.shape[-1])
            return x.reshape(*lead, rows, x.shape[-1])

        theta_c = theta + direction.unsqueeze(-2) * eps_all.unsqueeze(-1)
        log_side_c = log_side + side_direction.unsqueeze(-1) * eps_all
        side_c = torch.exp(log_side_c)
        z = side_c[..., None, None] * draws["u"].unsqueeze(-3)
        a = problem.actions(theta_c, z).reshape(*lead, rows, -1)
        side_rows = side_c.unsqueeze(-1).expand(*lead, pairs, batch).reshape(*lead, rows)
        cand = eps_all[..., None, None].expand(*lead, pairs, batch, 1).reshape(*lead, rows, 1)
        index = draws["replay"]
        u, latent_noise = per_row(draws["u"]), per_row(draws["latent_noise"])
        a_r, s_r = per_row(replay_a[index]), per_row(replay_s_n[index])
        kl_noise = per_row(draws["kl_noise"])
        kl_layers = networks.unflatten(kl_params, {"kl_critic": self.kl_depth})["kl_critic"]

        per_rows = {"u": u, "side": side_rows, "latent_noise": latent_noise, "a_r": a_r,
                    "s_r": s_r, "kl_noise": kl_noise}  # fmt: skip
        grads, rewards = objective.candidate_grads_and_rewards(
            problem, self.depths, params, kl_layers, a, side_c, per_rows, obs_stats, cand
        )
        params, opt = optim.step(self.rule, params, grads, opt, self.schedule, self.foreach)

        nets = networks.unflatten(params, self.depths)
        index = draws["kl_replay"]
        a_rk, s_rk = replay_a[index], replay_s_n[index]

        def kl_loss(layers):
            loss_value, _ = objective.kl_critic_loss(
                problem, networks.unflatten(layers, {"kl_critic": self.kl_depth})["kl_critic"],
                nets, a_rk, s_rk, obs_stats, draws["kl_critic_noise"], eps[..., :1, None],
            )
            return torch.sum(loss_value)

        kl_grads = torch.func.grad(kl_loss)(kl_params)
        kl_params, kl_opt = optim.step(
            self.rule, kl_params, kl_grads, kl_opt, self.schedule, self.foreach
        )

        features = torch.stack([torch.ones_like(eps_all), eps_all, eps_all**2], -1)
        residual = torch.sum(features * kappa.unsqueeze(-2), -1) - rewards
        kappa = kappa - self.critic_lr * torch.sum(features * residual.unsqueeze(-1), -2) / pairs
        half = eps.shape[-1]
        slope = torch.mean((rewards[..., :half] - rewards[..., half:]) / (2.0 * eps), -1)
        metrics = {"reward": torch.mean(rewards, -1), "slope": slope}
        return params, kl_params, opt, kl_opt, kappa, metrics


@dataclass(frozen=True)
class PathwiseGradient:
    """The autodiff gradient of ``R`` in ``theta`` with the shared networks (diagnostics)."""

    problem: Problem

    def __call__(self, nets, theta, log_side, draws):
        cand = torch.zeros(CANDIDATE_FEATURES, device=theta.device)
        return torch.func.grad(
            lambda th: objective.skillset_reward(
                self.problem, nets, th, log_side, draws["u"], draws["latent_noise"], cand
            )["reward"]
        )(theta)


class PerParameter:
    """The per-parameter update ``update(state, draws) -> metrics`` and the draws it needs."""

    def __init__(self, problem: Problem, config: Config, state: State) -> None:
        self.problem, self.config = problem, config
        self.pp = pp = config.per_parameter
        self.n_theta = count_parameters(problem.policy_sizes)
        self.n_copies = self.n_theta + 1
        self.reward_functions = steps.RewardFunctions(problem, config, state)
        self.rule = steps.SkillsetRule.from_config(config, config.policy.optimizer, 1)
        self.skillset_opts = self.rule.init(state.theta, state.log_side)
        device = self.device = state.device
        self.scales = torch.cat([
            torch.full((self.n_theta,), pp.noise, device=device),
            torch.full((1,), config.skill_side.noise, device=device),
        ])
        # Row i moves theta_i by noise * eps; the last copy (the skill side) moves log l only.
        self.directions = pp.noise * torch.eye(self.n_copies, self.n_theta, device=device)
        self.side_directions = torch.zeros(self.n_copies, device=device)
        self.side_directions[-1] = config.skill_side.noise
        self.kappa = torch.zeros(self.n_copies, 3, device=device)
        self.copy_rule = CopyStep(
            problem,
            networks.depths(state.nets, copy_names(state.nets)),
            len(state.nets["kl_critic"]),
            pp.copy_optimizer,
            optim.Schedule(pp.copy_lr),
            pp.critic_lr,
        )
        # Over several ranks, this one computes the copies of its block (padding included).
        self.ranks = Ranks.current()
        self.block = (
            None if self.ranks.world == 1 else self.ranks.block_indices(self.n_copies).to(device)
        )
        self.copy_step = runtime.compiled(self.copy_rule)
        self.pathwise_gradient = runtime.compiled(PathwiseGradient(problem))
        self.cand = torch.zeros(CANDIDATE_FEATURES, device=device)

    def moments(self) -> list[torch.Tensor]:
        """Every optimiser moment and the inner critics (for the learner's finite check)."""
        return [
            *self.reward_functions.moments(), *self.rule.moments(self.skillset_opts), self.kappa
        ]

    def state_arrays(self, state: State) -> dict:
        """The optimisers' states and the inner critics as the checkpoint's ``state.*`` arrays."""
        return {
            **self.reward_functions.state_arrays(state),
            **self.rule.state_arrays(self.skillset_opts),
            "state.kappa": to_numpy(self.kappa),
        }

    def load_state_arrays(self, state: State, arrays: dict) -> None:
        """Continue from the optimiser states and inner critics of a checkpoint."""
        self.reward_functions.load_state_arrays(state, arrays)
        self.skillset_opts = self.rule.load_state_arrays(arrays, self.device)
        self.kappa = from_numpy(arrays["state.kappa"], self.device)

    def draw(self, generator: torch.Generator, state: State) -> dict[str, draw_lib.Draws]:
        """The random inputs of one update."""
        config, problem, pp = self.config, self.problem, self.pp
        latent, skill = config.reward.latent_dim, problem.skill_dim
        members = config.reward.kl_critics
        recent = (problem.replay_recent, problem.replay_recent_fraction)
        return {
            "shared": draw_lib.reward_steps(
                generator, state.replay, (config.reward.inner_steps,), config.reward.batch,
                skill, latent, members, *recent,
            ),
            "copies": draw_lib.copy_steps(
                generator, state.replay, (pp.inner_steps, self.n_copies), pp.candidates,
                pp.batch, skill, latent, members, *recent,
            ),
            "pathwise": draw_lib.skillset_steps(generator, (), config.reward.batch, skill, latent),
            "report": draw_lib.skillset_steps(generator, (), config.reward.batch, skill, latent),
        }

    def copies_round(self, state: State, draws: draw_lib.Draws) -> steps.Metrics:
        """Warm-start every copy from the shared networks and fine-tune it on its candidates.

        Trains ``self.kappa``; returns the per-step, per-copy mean candidate reward and
        antithetic slope (``[steps, copies]``).
        """
        block = self.block
        kappa, directions, side_directions = self.kappa, self.directions, self.side_directions
        if block is not None:
            kappa, directions = kappa.index_select(0, block), directions.index_select(0, block)
            side_directions = side_directions.index_select(0, block)
            draws = {name: value.index_select(1, block) for name, value in draws.items()}
        copies = kappa.shape[0]
        params = networks.stack_copies(networks.flatten(state.nets, copy_names(state.nets)), copies)
        kl_params = networks.stack_copies(networks.flatten(state.nets, ("kl_critic",)), copies)
        opt = optim.init(params, self.pp.copy_optimizer)
        kl_opt = optim.init(kl_params, self.pp.copy_optimizer)
        replay_s_n, obs_stats = copy_inputs(self.problem, state)
        rows = []
        for index in range(draws["u"].shape[0]):
            params, kl_params, opt, kl_opt, kappa, metrics = self.copy_step(
                params, kl_params, opt, kl_opt, kappa, directions,
                side_directions, state.theta, state.log_side, state.replay.a,
                replay_s_n, obs_stats, draw_lib.at(draws, index),
            )
            rows.append(metrics)
        metrics = {name: torch.stack([row[name] for row in rows]) for name in rows[0]}
        if block is None:
            self.kappa = kappa
            return metrics
        self.kappa = self.ranks.gather(kappa, self.n_copies)
        return {name: self.ranks.gather(value, self.n_copies, 1) for name, value in metrics.items()}

    def update(self, state: State, draws: dict[str, draw_lib.Draws]) -> steps.Metrics:
        """Shared reward functions, copies, inner critics, then one step of the skillset."""
        shared_metrics = self.reward_functions.round(state, draws["shared"])
        copy_metrics = self.copies_round(state, draws["copies"])
        gradient = self.kappa[:, 1] / self.scales
        g_theta, g_side = gradient[: self.n_theta], gradient[self.n_theta]
        reference = self.pathwise_gradient(
            state.nets, state.theta, state.log_side, draws["pathwise"]
        )
        cosine = torch.dot(g_theta, reference) / (
            torch.linalg.vector_norm(g_theta) * torch.linalg.vector_norm(reference) + 1e-12
        )
        state.theta, state.log_side, self.skillset_opts = self.rule.descend(
            state.theta, state.log_side, -g_theta, -g_side, self.skillset_opts
        )
        slopes = copy_metrics["slope"][:, : self.n_theta]
        snr = torch.abs(torch.mean(slopes, 0)) / (
            torch.std(slopes, 0, correction=0) / slopes.shape[0] ** 0.5 + 1e-12
        )
        reward_terms = objective.skillset_reward(
            self.problem, state.nets, state.theta, state.log_side,
            draws["report"]["u"], draws["report"]["latent_noise"], self.cand,
        )
        return {
            **shared_metrics,
            **reward_terms,
            "candidate_reward": torch.mean(copy_metrics["reward"]),
            "gradient_cosine_vs_pathwise": cosine,
            "critic_slope_snr_median": torch.quantile(snr, 0.5),
            "grad_norm_theta": torch.linalg.vector_norm(g_theta),
            "grad_log_side": g_side,
        }
