"""The ``paper`` estimator in torch: OPEB's nested bandit actor-critics (appendices C and D).

The recipe and the state of ``backends/jax/paper.py``, name for name (``docs/algorithm.md``,
"The paper estimator"):

- ``lambda``: the inner actor ``f_lambda(s0, l) = base + slope (log l - log l_0)``; ``theta`` is
  kept equal to ``f_lambda(s0, l)`` at the current ``l``;
- ``log_side``: the outer actor ``f_psi(s0)`` (one start state: a free scalar);
- ``copies`` / ``copies_opt``: one set of ``p_eta``, ``p_alpha``, ``q_phi``, ``Q_KL`` per policy
  parameter, stacked on a leading copies axis, with their Adam states; they persist across
  updates and train with Eq. 7 on their own candidates
  ``log l~ = log l + skill_side.noise * vl``, ``theta~ = f_lambda(s0, l~) + paper.noise * vx * e_i``
  (their candidate-feature input stays zero);
- ``kappa`` ``[n_theta, 4]``: the bilinear inner critics, trained by normalised LMS on the
  candidates' rewards and re-centred exactly whenever the skillset moves;
- ``nu`` ``[3]``: the outer critic, a quadratic of the log side.

Per update: the shared reward functions take their Eq.-7 steps; every copy takes
``paper.inner_steps`` steps on an antithetic block of candidates (``+-vx`` x ``+-vl``) and fits its
inner critic to their rewards; the inner actor ascends ``sum_i Q_kappa_i``; ``Q_nu`` is fitted to
the inner critics' mean value and the outer actor ascends it. The copies' step is batched over
the copies axis (weights ``[copies, in, out]``, batched matmuls, as in
:mod:`backends.torch.per_parameter`); the critics' and actors' math is :mod:`backends.core`'s.

Random inputs are drawn up front (:meth:`Paper.draw`) in the order of the JAX update's key
splits: shared steps, copies' steps, the copies' reference draws, pathwise, outer critic, report.
Over several ``torchrun`` ranks every rank computes all copies (the same numbers on each).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from backends import core
from backends.core import count_parameters
from backends.torch import draws as draw_lib
from backends.torch import networks, objective, optim, resume, runtime, steps
from backends.torch.networks import CANDIDATE_FEATURES, from_numpy, to_numpy
from backends.torch.objective import Problem
from backends.torch.per_parameter import PathwiseGradient, copy_inputs, copy_names
from backends.torch.state import State
from opeb_cli.checkpoint import CheckpointError
from opeb_cli.config import Config

EPS_CLIP = 3.0  # the candidates' normalised noise is clipped to +-3, as in the JAX backend
LAMBDA_NAMES = [".base", ".slope"]


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The cosine of two vectors (0 when one is zero)."""
    return torch.dot(a, b) / (torch.linalg.vector_norm(a) * torch.linalg.vector_norm(b) + 1e-12)


def batched_nlms(coef: torch.Tensor, features, targets, lr: float) -> torch.Tensor:
    """:func:`backends.core.nlms_step` for every copy: ``coef`` ``[copies, F]``, ``features``
    ``[copies, rows, F]``, ``targets`` ``[copies, rows]``."""
    return torch.func.vmap(lambda c, f, t: core.nlms_step(c, f, t, lr))(coef, features, targets)


def copy_rewards(problem: Problem, nets: dict, theta, log_side, u, latent_noise, cand):
    """``R_i(s0, l, theta_i)`` of every copy ``i`` with its own networks ``[copies]``: ``theta``
    ``[copies, n_theta]``, one batch of skills ``u`` shared by all copies."""
    side = torch.exp(log_side)
    a = problem.actions(theta, side * u)
    log_q = torch.mean(
        objective.posterior_log_prob(problem, nets, a, u, side, latent_noise, cand), -1
    )
    _, penalty = objective.kl_penalty(
        problem, objective.kl_critic_values(problem, nets["kl_critic"], a, cand)
    )
    return core.reward(core.skill_entropy(problem.skill_dim, side), log_q, penalty)


@dataclass(frozen=True)
class PaperCopyStep:
    """One Eq.-7 step of every persistent copy at its own candidates, and of its inner critic.

    ``params`` / ``kl_params`` are the copies' networks flattened and stacked ``[copies, ...]``,
    ``kappa`` ``[copies, 4]``, ``signs`` the antithetic block ``[S, 2]``, ``onehot``
    ``[copies, n_theta]`` (copy ``i`` moves ``theta_i``), ``base``/``slope`` the inner actor.
    """

    problem: Problem
    depths: dict[str, int]
    kl_depth: int
    schedule: optim.Schedule
    critic_lr: float
    noise: float
    side_noise: float
    log_ref: float
    foreach: bool = True

    def candidates(self, eps, signs, onehot, base, slope, log_side):
        """The block's ``vx``, ``vl`` and ``log l~`` ``[copies, K]``, ``theta~`` ``[copies, K,
        n_theta]``."""
        e = torch.clamp(eps, -EPS_CLIP, EPS_CLIP)
        v = (signs * e).reshape(*e.shape[:-3], -1, 2)
        vx, vl = v[..., 0], v[..., 1]
        log_side_c = log_side + self.side_noise * vl
        theta_c = core.inner_actor(base, slope, log_side_c.unsqueeze(-1), self.log_ref)
        theta_c = theta_c + self.noise * vx.unsqueeze(-1) * onehot.unsqueeze(-2)
        return vx, vl, theta_c, log_side_c

    def __call__(self, params, kl_params, opt, kl_opt, kappa, signs, onehot, base, slope,
                 log_side, replay_a, replay_s_n, obs_stats, draws):
        problem = self.problem
        vx, vl, theta_c, log_side_c = self.candidates(
            draws["eps"], signs, onehot, base, slope, log_side
        )
        lead, count, batch = vx.shape[:-1], vx.shape[-1], draws["u"].shape[-2]
        rows = count * batch

        def per_row(x: torch.Tensor) -> torch.Tensor:
            """``[*lead, batch, k]`` repeated for every candidate: ``[*lead, rows, k]``."""
            return x.unsqueeze(-3).expand(*lead, count, batch, x.shape[-1]).reshape(
                *lead, rows, x.shape[-1]
            )

        side_c = torch.exp(log_side_c)
        z = side_c[..., None, None] * draws["u"].unsqueeze(-3)
        a = problem.actions(theta_c, z).reshape(*lead, rows, -1)
        side_rows = side_c.unsqueeze(-1).expand(*lead, count, batch).reshape(*lead, rows)
        cand = torch.zeros(CANDIDATE_FEATURES, device=a.device)  # by its data, not its input
        u, latent_noise = per_row(draws["u"]), per_row(draws["latent_noise"])
        a_r, s_r = replay_a[draws["replay"]], replay_s_n[draws["replay"]]
        kl_layers = networks.unflatten(kl_params, {"kl_critic": self.kl_depth})["kl_critic"]

        per_rows = {"u": u, "side": side_rows, "latent_noise": latent_noise, "a_r": a_r,
                    "s_r": s_r, "kl_noise": draws["kl_noise"]}  # fmt: skip
        grads, rewards = objective.candidate_grads_and_rewards(
            problem, self.depths, params, kl_layers, a, side_c, per_rows, obs_stats, cand
        )
        params, opt = optim.step("adam", params, grads, opt, self.schedule, self.foreach)
        kl_params, kl_opt = self.kl_step(params, kl_params, kl_opt, replay_a, replay_s_n,
                                         obs_stats, draws, cand)
        rewards = rewards.detach()
        features = core.inner_critic_features(vx, vl)
        kappa = batched_nlms(kappa, features, rewards, self.critic_lr)
        # The block's own least-squares slope in vx: the level and the l-terms cancel in it.
        slope_vx = torch.sum(vx * rewards, -1) / torch.sum(vx * vx, -1)
        metrics = {"reward": torch.mean(rewards, -1), "slope": slope_vx}
        return params, kl_params, opt, kl_opt, kappa, metrics

    def kl_step(self, params, kl_params, kl_opt, replay_a, replay_s_n, obs_stats, draws, cand):
        """One Adam step of every copy's KL critics on the replay KL of their own batches."""
        nets = networks.unflatten(params, self.depths)
        index = draws["kl_replay"]
        a_rk, s_rk = replay_a[index], replay_s_n[index]

        def kl_loss(layers):
            loss_value, _ = objective.kl_critic_loss(
                self.problem,
                networks.unflatten(layers, {"kl_critic": self.kl_depth})["kl_critic"],
                nets, a_rk, s_rk, obs_stats, draws["kl_critic_noise"], cand,
            )
            return torch.sum(loss_value)

        kl_grads = torch.func.grad(kl_loss)(kl_params)
        return optim.step("adam", kl_params, kl_grads, kl_opt, self.schedule, self.foreach)


@dataclass(frozen=True)
class OwnGradient:
    """``d R_i / d theta_i`` of every copy ``i`` with its own networks, at one skillset."""

    problem: Problem
    depths: dict[str, int]
    kl_depth: int

    def __call__(self, params, kl_params, theta, onehot, log_side, draws):
        nets = {
            **networks.unflatten(params, self.depths),
            **networks.unflatten(kl_params, {"kl_critic": self.kl_depth}),
        }
        cand = torch.zeros(CANDIDATE_FEATURES, device=theta.device)

        def total(th: torch.Tensor) -> torch.Tensor:
            # copy i's reward reads row i only, so row i of the gradient is copy i's own
            return torch.sum(copy_rewards(
                self.problem, nets, th, log_side, draws["u"], draws["latent_noise"], cand
            ))

        grads = torch.func.grad(total)(theta.expand(*onehot.shape).contiguous())
        return torch.sum(grads * onehot, -1)


class Paper:
    """The paper update ``update(state, draws) -> metrics``, its draws and its persistent state."""

    def __init__(self, problem: Problem, config: Config, state: State) -> None:
        self.problem, self.config = problem, config
        self.pc = pc = config.paper
        self.n_theta = n_theta = count_parameters(problem.policy_sizes)
        self.sigma, self.sigma_l = pc.noise, config.skill_side.noise
        self.learn_side = config.skill_side.learn and self.sigma_l > 0
        self.log_ref = math.log(config.skill_side.initial)
        device = self.device = state.device
        rows = [[1, 1], [1, -1], [-1, 1], [-1, -1]] if self.learn_side else [[1, 0], [-1, 0]]
        self.signs = torch.tensor(rows, dtype=torch.float32, device=device)
        self.onehot = torch.eye(n_theta, device=device)
        self.names = copy_names(state.nets)
        self.kl_depth = len(state.nets["kl_critic"])
        self.depths = networks.depths(state.nets, self.names)
        self.reward_functions = steps.RewardFunctions(problem, config, state)
        self.rule = steps.SkillsetRule.from_config(config, config.policy.optimizer, 1)
        self.copy_step = runtime.compiled(PaperCopyStep(
            problem, self.depths, self.kl_depth, optim.Schedule(pc.copy_lr), pc.critic_lr,
            self.sigma, self.sigma_l, self.log_ref,
        ))
        self.own_gradient = runtime.compiled(OwnGradient(problem, self.depths, self.kl_depth))
        self.pathwise_gradient = runtime.compiled(PathwiseGradient(problem))
        self.cand = torch.zeros(CANDIDATE_FEATURES, device=device)
        self.reset(state)

    def reset(self, state: State) -> None:
        """The persistent state of a fresh run: copies of the shared networks, zero critics."""
        self.base, self.slope = state.theta.clone(), torch.zeros_like(state.theta)
        self.policy_opt = optim.init([self.base, self.slope], self.rule.rule)
        self.side_opt = optim.init([state.log_side])
        self.fresh_copies(state)
        self.kappa = torch.zeros(self.n_theta, core.INNER_CRITIC_FEATURES, device=self.device)
        self.nu = torch.zeros(core.OUTER_CRITIC_FEATURES, device=self.device)

    def fresh_copies(self, state: State) -> None:
        """Every copy equal to the shared networks (without the encoder), Adam states fresh."""
        self.params = networks.stack_copies(networks.flatten(state.nets, self.names), self.n_theta)
        self.kl_params = networks.stack_copies(
            networks.flatten(state.nets, ("kl_critic",)), self.n_theta
        )
        self.copy_opt, self.copy_kl_opt = optim.init(self.params), optim.init(self.kl_params)

    # --- the checkpoint's state.* arrays ------------------------------------------------------

    def _copy_slots(self, state: State) -> list[tuple[str, str, str, list[str], list[str]]]:
        """Per half of the copies (Eq.-7 networks, KL critics): the parameters' and the
        optimiser's attributes, the half's name in ``copies_opt``, and the name suffixes of its
        parameters (``state.copies<suffix>``) and of its moments."""
        networks_names = resume.parameter_names(state.nets, self.names)
        return [
            ("params", "copy_opt", "networks", networks_names, networks_names),
            ("kl_params", "copy_kl_opt", "kl_critic",
             resume.parameter_names(state.nets, ("kl_critic",)),
             resume.layer_names(self.kl_depth)),
        ]

    def moments(self) -> list[torch.Tensor]:
        """Every optimiser moment, the copies and the critics (for the learner's finite check)."""
        copies = [
            *self.params, *self.kl_params, *self.copy_opt[1], *self.copy_opt[2],
            *self.copy_kl_opt[1], *self.copy_kl_opt[2],
        ]
        return [
            *self.reward_functions.moments(), *self.rule.moments((self.policy_opt, self.side_opt)),
            *copies, self.kappa, self.nu, self.base, self.slope,
        ]

    def state_arrays(self, state: State) -> dict:
        """The estimator's state as the checkpoint's ``state.*`` arrays (the JAX layout)."""
        arrays = {
            **self.reward_functions.state_arrays(state),
            **resume.optimiser_to_arrays(
                "policy_opt", self.policy_opt, self.rule.rule, LAMBDA_NAMES, schedule=True
            ),
            **resume.optimiser_to_arrays("side_opt", self.side_opt, "adam", [""], schedule=True),
            "state.lambda.base": to_numpy(self.base),
            "state.lambda.slope": to_numpy(self.slope),
            "state.kappa": to_numpy(self.kappa),
            "state.nu": to_numpy(self.nu),
        }
        for params, opt, half, names, moment_names in self._copy_slots(state):
            for name, tensor in zip(names, getattr(self, params)):
                arrays[f"state.copies{name}"] = to_numpy(tensor)
            opt_arrays = resume.optimiser_to_arrays(
                f"copies_opt.{half}", getattr(self, opt), "adam", moment_names, schedule=False
            )
            # JAX vmaps each copy's Adam state: one step count per copy, all equal.
            count = f"state.copies_opt.{half}.adam.count"
            opt_arrays[count] = np.full((self.n_theta,), opt_arrays[count], np.int32)
            arrays |= opt_arrays
        return arrays

    def load_state_arrays(self, state: State, arrays: dict) -> None:
        """Continue from a checkpoint's arrays (written by this backend or by JAX)."""
        device = self.device
        self.reward_functions.load_state_arrays(state, arrays)
        self.policy_opt = resume.optimiser_from_arrays(
            arrays, "policy_opt", self.rule.rule, LAMBDA_NAMES, schedule=True, device=device
        )
        self.side_opt = resume.optimiser_from_arrays(
            arrays, "side_opt", "adam", [""], schedule=True, device=device
        )
        self.base = from_numpy(arrays["state.lambda.base"], device)
        self.slope = from_numpy(arrays["state.lambda.slope"], device)
        self.kappa = from_numpy(arrays["state.kappa"], device)
        self.nu = from_numpy(arrays["state.nu"], device)
        for params, opt, half, names, moment_names in self._copy_slots(state):
            setattr(self, params, [from_numpy(arrays[f"state.copies{n}"], device) for n in names])
            count = f"state.copies_opt.{half}.adam.count"
            counts = np.asarray(arrays[count])
            if counts.size == 0 or np.any(counts != counts.flat[0]):
                raise CheckpointError(f"checkpoint array {count!r}: the copies' step counts differ")
            scalar = {**arrays, count: counts.flat[0]}
            setattr(self, opt, resume.optimiser_from_arrays(
                scalar, f"copies_opt.{half}", "adam", moment_names, schedule=False,
                device=device,
            ))

    # --- one update -----------------------------------------------------------------------------

    def draw(self, generator: torch.Generator, state: State) -> dict:
        """The random inputs of one update, in the order of the JAX update's key splits."""
        config, problem, pc = self.config, self.problem, self.pc
        latent, skill = config.reward.latent_dim, problem.skill_dim
        members = config.reward.kl_critics
        recent = (problem.replay_recent, problem.replay_recent_fraction)
        host = generator.device
        copies = draw_lib.reward_steps(
            generator, state.replay, (pc.inner_steps, self.n_theta), pc.batch, skill, latent,
            members, *recent,
        )
        shape = (pc.inner_steps, self.n_theta, pc.candidates, 1, 2)
        copies["eps"] = torch.randn(shape, generator=generator, device=host)
        return {
            "shared": draw_lib.reward_steps(
                generator, state.replay, (config.reward.inner_steps,), config.reward.batch,
                skill, latent, members, *recent,
            ),
            "copies": copies,
            "reference": draw_lib.skillset_steps(generator, (), config.reward.batch, skill, latent),
            "pathwise": draw_lib.skillset_steps(generator, (), config.reward.batch, skill, latent),
            "outer": torch.randn(
                (pc.outer_steps, pc.outer_candidates), generator=generator, device=host
            ),
            "report": draw_lib.skillset_steps(generator, (), config.reward.batch, skill, latent),
        }

    def f_lambda(self, base, slope, log_side) -> torch.Tensor:
        """The inner actor at ``log_side`` (any shape; its entries along a new last axis)."""
        return core.inner_actor(base, slope, log_side, self.log_ref)

    def copies_round(self, state: State, draws: draw_lib.Draws, reference: draw_lib.Draws):
        """Every copy's inner steps, then each copy's own autodiff slope.

        Trains the copies and ``self.kappa``; returns per-step, per-copy metrics ``[steps,
        copies]`` and the own gradients ``[copies]``.
        """
        replay_s_n, obs_stats = copy_inputs(self.problem, state)
        if self.pc.copies == "rebuilt":  # the ablation: every update starts each copy afresh
            self.fresh_copies(state)
        rows = []
        for index in range(draws["u"].shape[0]):
            (self.params, self.kl_params, self.copy_opt, self.copy_kl_opt, self.kappa,
             metrics) = self.copy_step(
                self.params, self.kl_params, self.copy_opt, self.copy_kl_opt, self.kappa,
                self.signs, self.onehot, self.base, self.slope, state.log_side, state.replay.a,
                replay_s_n, obs_stats, draw_lib.at(draws, index),
            )
            rows.append(metrics)
        metrics = {name: torch.stack([row[name] for row in rows]) for name in rows[0]}
        theta = self.f_lambda(self.base, self.slope, state.log_side)
        own = self.own_gradient(
            self.params, self.kl_params, theta, self.onehot, state.log_side, reference
        )
        return metrics, own

    def inner_values(self, base, slope, kappa, centre_log, log_side):
        """``Q_kappa_i(s0, l~, f_lambda(s0, l~)_i)`` for every copy ``i``: ``[..., n_theta]`` for
        ``log_side`` ``[...]``, in the critics' frame: the offset from the current inner actor's
        output (``self.base``, ``self.slope``) at the same ``l~``."""
        log_side = torch.as_tensor(log_side, device=kappa.device)
        at = log_side.unsqueeze(-1)
        centre = self.f_lambda(self.base, self.slope, at)
        vx = (self.f_lambda(base, slope, at) - centre) / self.sigma
        if self.learn_side:
            vl = ((log_side - centre_log) / self.sigma_l).unsqueeze(-1).expand_as(vx)
        else:
            vl = torch.zeros_like(vx)
        return torch.sum(core.inner_critic_features(vx, vl) * kappa, -1)

    def actor_gradient(self, theta, log_side):
        """``dJ/dbase`` and ``dJ/dslope`` of ``J(lambda) = sum_i Q_kappa_i``, averaged over
        ``l`` and ``log l +- skill_side.noise``."""
        if self.learn_side:
            sides = log_side + self.sigma_l * torch.tensor([-1.0, 0.0, 1.0], device=theta.device)
        else:
            sides = log_side.reshape(1)

        def objective_j(base, slope):
            values = self.inner_values(base, slope, self.kappa, log_side, sides)
            return torch.mean(torch.sum(values, -1))

        return torch.func.grad(objective_j, argnums=(0, 1))(self.base, self.slope)

    def outer_round(self, draws: torch.Tensor, log_side):
        """``Q_nu`` fitted toward the inner critics' mean value at ``f_lambda(s0, l~)``; returns
        the mean target of each step."""
        means = []
        for e in torch.clamp(draws, -EPS_CLIP, EPS_CLIP):
            vl = torch.cat([e, -e])
            values = self.inner_values(
                self.base, self.slope, self.kappa, log_side, log_side + self.sigma_l * vl
            )
            targets = torch.mean(values, -1)
            self.nu = core.nlms_step(
                self.nu, core.outer_critic_features(vl), targets, self.pc.outer_critic_lr
            )
            means.append(torch.mean(targets))
        return torch.stack(means)

    def outer_step(self, draws: torch.Tensor, log_side):
        """The outer critic and actor: the new ``log l``, its gradient, the critic's target."""
        outer_target = torch.mean(
            self.inner_values(self.base, self.slope, self.kappa, log_side, log_side)
        )
        if not self.learn_side:
            return log_side, torch.zeros((), device=log_side.device), outer_target, 0.0
        if self.pc.outer_critic:
            outer_target = torch.mean(self.outer_round(draws, log_side))
            g_side = self.nu[1] / self.sigma_l
        else:  # the ablation: the inner critics' mean slope in log l~, at theta_mid
            g_side = torch.mean(self.kappa[:, 2]) / self.sigma_l
        (new_log_side,), self.side_opt = optim.step(
            "adam", [log_side], [-g_side], self.side_opt, self.rule.side
        )
        new_log_side = torch.clamp(new_log_side, *self.rule.bounds)
        dl = (new_log_side - log_side) / self.sigma_l
        self.nu = core.recentre_outer_critic(self.nu, dl)
        return new_log_side, g_side, outer_target, dl

    def update(self, state: State, draws: dict) -> steps.Metrics:
        """Shared reward functions, copies and inner critics, inner actor, outer critic, actor."""
        shared_metrics = self.reward_functions.round(state, draws["shared"])
        copy_metrics, own_reference = self.copies_round(state, draws["copies"], draws["reference"])
        theta, log_side = state.theta, state.log_side
        reference = self.pathwise_gradient(state.nets, theta, log_side, draws["pathwise"])

        g_base, g_slope = self.actor_gradient(theta, log_side)
        g_theta = g_base  # the estimate of dR/dtheta the inner actor follows
        if not self.pc.l_conditioned:
            g_slope = torch.zeros_like(g_slope)
        old_slope = self.slope
        step_base, step_slope = core.clip_to_norm([g_base, g_slope], self.rule.max_norm)
        (self.base, self.slope), self.policy_opt = optim.step(
            self.rule.rule, [self.base, self.slope], [-step_base, -step_slope], self.policy_opt,
            self.rule.policy, b1=self.rule.beta1,
        )
        theta_mid = self.f_lambda(self.base, self.slope, log_side)
        per_vl = (self.slope - old_slope) * (self.sigma_l / self.sigma)
        self.kappa = core.recentre_inner_critic(
            self.kappa, (theta_mid - theta) / self.sigma, 0.0, per_vl
        )
        new_log_side, g_side, outer_target, dl = self.outer_step(draws["outer"], log_side)
        new_theta = self.f_lambda(self.base, self.slope, new_log_side)
        # in the critics' frame a move of l alone moves only vl: theta follows f_lambda(l~)
        self.kappa = core.recentre_inner_critic(self.kappa, 0.0, dl)
        state.theta, state.log_side = new_theta, new_log_side

        slopes = copy_metrics["slope"]
        snr = torch.abs(torch.mean(slopes, 0)) / (
            torch.std(slopes, 0, correction=0) / slopes.shape[0] ** 0.5 + 1e-12
        )
        reward_terms = objective.skillset_reward(
            self.problem, state.nets, new_theta, new_log_side,
            draws["report"]["u"], draws["report"]["latent_noise"], self.cand,
        )
        return {
            **shared_metrics,
            **reward_terms,
            "candidate_reward": torch.mean(copy_metrics["reward"]),
            "gradient_cosine_vs_pathwise": cosine(g_theta, reference),
            "gradient_cosine_vs_copies": cosine(g_theta, own_reference),
            "critic_slope_snr_median": torch.quantile(snr, 0.5),
            "grad_norm_theta": torch.linalg.vector_norm(g_theta),
            "grad_log_side": g_side,
            "outer_critic_target": outer_target,
            "inner_actor_slope_norm": torch.linalg.vector_norm(self.slope),
        }
