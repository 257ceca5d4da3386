"""Optimisation steps shared by both estimators: the reward functions, the KL critics, the skillset.

Each step is a pure function of tensors, differentiated with ``torch.func.grad_and_value`` and
stepped with the functional optimisers of :mod:`backends.torch.optim`, so that
:func:`backends.torch.runtime.compiled` can compile it whole (forward, backward and optimiser in
one graph, as ``jax.jit`` does for the JAX backend). The small classes here hold what a step
does not change (the task, step sizes, layouts) and the optimiser states between steps.

- :class:`RewardFunctions`: one Adam step of Eq. 7 on the shared latent model, abstraction and
  posterior, then one Adam step of every KL critic on the replay KL of its own batch;
- :class:`SkillsetRule`: one step of ``theta`` (inner actor) and, when learned, of ``log l``
  (outer actor) along a loss gradient, step sizes decaying linearly over the budget
  (``policy.lr_final_fraction``), ``log l`` clipped to its bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from backends import core
from backends.torch import draws as draw_lib
from backends.torch import networks, objective, optim, resume, runtime
from backends.torch.objective import Problem
from backends.torch.state import State
from opeb_cli.config import Config

Metrics = dict[str, torch.Tensor]


def mean_metrics(rows: list[Metrics]) -> Metrics:
    """Average a list of metric dicts, name by name."""
    return {name: torch.mean(torch.stack([row[name] for row in rows])) for name in rows[0]}


@dataclass(frozen=True)
class RewardStep:
    """One Eq.-7 step and one KL-critic step of one set of reward networks (pure)."""

    problem: Problem
    depths: dict[str, int]
    kl_depth: int
    schedule: optim.Schedule
    kl_schedule: optim.Schedule
    kl_warmup: tuple[int, float] = (0, 1.0)
    kl_free: tuple[float, int] = (0.0, 0)

    def __call__(self, params, kl_params, opt, kl_opt, theta, log_side, replay_a, replay_s_n,
                 obs_stats, draws):
        problem = self.problem
        cand = torch.zeros(networks.CANDIDATE_FEATURES, device=theta.device)
        side = torch.exp(log_side)
        a = problem.actions(theta, side * draws["u"])
        a_r, s_r = replay_a[draws["replay"]], replay_s_n[draws["replay"]]
        # The steps this Adam has taken (optim's count), as JAX reads optax's count.
        weight = core.kl_weight(opt[0], *self.kl_warmup)
        free_nats = core.free_nats(opt[0], *self.kl_free)

        def loss(trainable):
            nets = networks.unflatten(trainable, self.depths)
            log_q, kl = objective.reward_function_terms(
                problem, nets, a, draws["u"], side, draws["latent_noise"], a_r, s_r, obs_stats,
                draws["kl_noise"], cand, cand,
            )
            log_q, kl = torch.mean(log_q), torch.mean(kl)
            objective_value = core.reward_function_objective(
                log_q, kl, weight, free_nats
            )
            return -objective_value, (log_q, kl)

        grads, (neg_j, (log_q, kl)) = torch.func.grad_and_value(loss, has_aux=True)(params)
        params, opt = optim.step("adam", params, grads, opt, self.schedule)

        nets = networks.unflatten(params, self.depths)
        a_rk, s_rk = replay_a[draws["kl_replay"]], replay_s_n[draws["kl_replay"]]

        def kl_loss(layers):
            loss_value, target = objective.kl_critic_loss(
                problem, networks.unflatten(layers, {"kl_critic": self.kl_depth})["kl_critic"],
                nets, a_rk, s_rk, obs_stats, draws["kl_critic_noise"], cand,
            )
            return loss_value, target

        kl_grads, (kl_loss_value, kl_target) = torch.func.grad_and_value(kl_loss, has_aux=True)(
            kl_params
        )
        kl_params, kl_opt = optim.step("adam", kl_params, kl_grads, kl_opt, self.kl_schedule)
        metrics = {
            "objective": -neg_j,
            "log_q_train": log_q,
            "kl_replay": kl,
            "kl_critic_loss": kl_loss_value,
            "kl_critic_target": kl_target,
        }
        if self.kl_warmup[0] > 0:
            metrics["kl_weight"] = weight
        return params, kl_params, opt, kl_opt, metrics


class RewardFunctions:
    """The shared reward networks' steps at the current skillset, with their Adam states."""

    def __init__(self, problem: Problem, config: Config, state: State) -> None:
        self.names = networks.trainable_names(state.nets)
        self.step_fn = runtime.compiled(
            RewardStep(
                problem,
                networks.depths(state.nets, self.names),
                len(state.nets["kl_critic"]),
                optim.Schedule(config.reward.lr),
                optim.Schedule(config.reward.kl_critic_lr),
                (config.reward.kl_warmup_steps, config.reward.kl_warmup_start),
                (config.reward.kl_free_nats, config.reward.kl_free_steps),
            )
        )
        self.opt = optim.init(networks.flatten(state.nets, self.names))
        self.kl_opt = optim.init(networks.flatten(state.nets, ("kl_critic",)))

    def _slots(self, state: State) -> list[tuple[str, str, list[str]]]:
        """(attribute, checkpoint prefix, moment names) of the two Adam states."""
        kl_names = resume.layer_names(len(state.nets["kl_critic"]))
        return [
            ("opt", "reward_opt.networks", resume.parameter_names(state.nets, self.names)),
            ("kl_opt", "reward_opt.kl_critic", kl_names),
        ]

    def moments(self) -> list[torch.Tensor]:
        """Every Adam moment tensor (for the finite check)."""
        return [*self.opt[1], *self.opt[2], *self.kl_opt[1], *self.kl_opt[2]]

    def state_arrays(self, state: State) -> dict:
        """The Adam states as ``state.reward_opt.*`` arrays."""
        arrays = {}
        for attribute, prefix, names in self._slots(state):
            arrays |= resume.optimiser_to_arrays(
                prefix, getattr(self, attribute), "adam", names, schedule=False
            )
        return arrays

    def load_state_arrays(self, state: State, arrays: dict) -> None:
        for attribute, prefix, names in self._slots(state):
            setattr(
                self, attribute,
                resume.optimiser_from_arrays(
                    arrays, prefix, "adam", names, schedule=False, device=state.device
                ),
            )

    def step(self, state: State, draws: draw_lib.Draws) -> Metrics:
        """One step of the shared networks in ``state`` (replaced by their new values)."""
        params, kl_params, self.opt, self.kl_opt, metrics = self.step_fn(
            networks.flatten(state.nets, self.names),
            networks.flatten(state.nets, ("kl_critic",)),
            self.opt,
            self.kl_opt,
            state.theta,
            state.log_side,
            state.replay.a,
            state.replay.s_n,
            state.obs_stats,
            draws,
        )
        state.nets = {
            **networks.unflatten(params, networks.depths(state.nets, self.names)),
            "kl_critic": networks.unflatten(kl_params, {"kl_critic": len(state.nets["kl_critic"])})[
                "kl_critic"
            ],
        }
        return metrics

    def round(self, state: State, draws: draw_lib.Draws) -> Metrics:
        """One step per leading entry of ``draws``; the metrics averaged over the steps."""
        steps = draws["u"].shape[0]
        return mean_metrics([self.step(state, draw_lib.at(draws, i)) for i in range(steps)])


@dataclass(frozen=True)
class SkillsetRule:
    """How the skillset moves: ``rule`` (adam or sgd) on ``theta``, Adam on ``log l``."""

    rule: str
    policy: optim.Schedule
    side: optim.Schedule
    learn_side: bool
    bounds: tuple[float, float]
    beta1: float = optim.B1  # Adam's first-moment decay on theta (``policy.adam_beta1``)
    max_norm: float = 0.0  # theta's gradient held to this norm first (``policy.max_grad_norm``)

    @classmethod
    def from_config(cls, config: Config, rule: str, steps_per_update: int) -> SkillsetRule:
        total = config.budget.updates * steps_per_update
        final = config.policy.lr_final_fraction
        return cls(
            rule,
            optim.Schedule(config.policy.lr, final, total),
            optim.Schedule(config.skill_side.lr, final, total),
            config.skill_side.learn,
            (math.log(config.skill_side.minimum), math.log(config.skill_side.maximum)),
            config.policy.adam_beta1,
            config.policy.max_grad_norm,
        )

    def init(self, theta: torch.Tensor, log_side: torch.Tensor) -> tuple:
        return optim.init([theta], self.rule), optim.init([log_side])

    @staticmethod
    def moments(opts: tuple) -> list[torch.Tensor]:
        """Every moment tensor of the two optimisers (for the finite check)."""
        return [tensor for opt in opts for tensor in (*opt[1], *opt[2])]

    def state_arrays(self, opts: tuple) -> dict:
        """The two optimisers' states as ``state.policy_opt.*`` and ``state.side_opt.*``."""
        return resume.optimiser_to_arrays(
            "policy_opt", opts[0], self.rule, [""], schedule=True
        ) | resume.optimiser_to_arrays("side_opt", opts[1], "adam", [""], schedule=True)

    def load_state_arrays(self, arrays: dict, device: torch.device | str = "cpu") -> tuple:
        return (
            resume.optimiser_from_arrays(
                arrays, "policy_opt", self.rule, [""], schedule=True, device=device
            ),
            resume.optimiser_from_arrays(
                arrays, "side_opt", "adam", [""], schedule=True, device=device
            ),
        )

    def descend(self, theta, log_side, g_theta, g_side, opts):
        """One step along the loss gradients ``g_theta``, ``g_side``; returns the new values."""
        policy_opt, side_opt = opts
        (g_theta,) = core.clip_to_norm([g_theta], self.max_norm)
        (theta,), policy_opt = optim.step(
            self.rule, [theta], [g_theta], policy_opt, self.policy, b1=self.beta1
        )
        if self.learn_side:
            (log_side,), side_opt = optim.step("adam", [log_side], [g_side], side_opt, self.side)
            log_side = torch.clamp(log_side, *self.bounds)
        return theta, log_side, (policy_opt, side_opt)
