"""The ``pathwise`` estimator in torch: shared reward functions, the skillset moved by autodiff.

With the reward functions held at their current fit, ``R(s0, l, theta)`` is differentiable in
``theta`` and ``log l`` through the policy's actions, the latent model and the KL critic (the
environment itself is never differentiated). Each update alternates ``every`` Eq.-7 steps of the
reward functions with one Adam step of the skillset, ``policy.steps_per_update`` times: the
schedule of ``backends/jax/pathwise.py``, with its random inputs drawn up front (:meth:`draw`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from backends.torch import draws as draw_lib
from backends.torch import objective, runtime, steps
from backends.torch.networks import CANDIDATE_FEATURES
from backends.torch.objective import Problem
from backends.torch.state import State
from opeb_cli.config import Config


@dataclass(frozen=True)
class SkillsetStep:
    """One ascent step of ``R`` in ``theta`` (and ``log l`` when it is learned), pure."""

    problem: Problem
    rule: steps.SkillsetRule

    def __call__(self, nets, theta, log_side, opts, draws):
        cand = torch.zeros(CANDIDATE_FEATURES, device=theta.device)

        def neg_reward(skillset):
            terms = objective.skillset_reward(
                self.problem, nets, skillset[0], skillset[1], draws["u"], draws["latent_noise"],
                cand,
            )
            return -terms["reward"], terms

        (g_theta, g_side), (_, terms) = torch.func.grad_and_value(neg_reward, has_aux=True)(
            (theta, log_side)
        )
        theta, log_side, opts = self.rule.descend(theta, log_side, g_theta, g_side, opts)
        terms = {
            **terms,
            "grad_norm_theta": torch.linalg.vector_norm(g_theta),
            "grad_log_side": g_side,
        }
        return theta, log_side, opts, terms


class Pathwise:
    """The phase-2 update ``update(state, draws) -> metrics`` and the draws it needs."""

    def __init__(self, problem: Problem, config: Config, state: State) -> None:
        self.problem, self.config = problem, config
        self.rounds = min(config.policy.steps_per_update, config.reward.inner_steps)
        self.every = max(1, config.reward.inner_steps // self.rounds)
        self.reward_functions = steps.RewardFunctions(problem, config, state)
        self.rule = steps.SkillsetRule.from_config(config, "adam", self.rounds)
        self.skillset_opts = self.rule.init(state.theta, state.log_side)
        self.skillset_step = runtime.compiled(SkillsetStep(problem, self.rule))

    def moments(self) -> list[torch.Tensor]:
        """Every optimiser moment (for the learner's finite check)."""
        return self.reward_functions.moments() + self.rule.moments(self.skillset_opts)

    def state_arrays(self, state: State) -> dict:
        """The optimisers' states as the checkpoint's ``state.*`` arrays."""
        return self.reward_functions.state_arrays(state) | self.rule.state_arrays(
            self.skillset_opts
        )

    def load_state_arrays(self, state: State, arrays: dict) -> None:
        """Continue from the optimiser states in a checkpoint's ``state.*`` arrays."""
        self.reward_functions.load_state_arrays(state, arrays)
        self.skillset_opts = self.rule.load_state_arrays(arrays, state.device)

    def draw(self, generator: torch.Generator, state: State) -> dict[str, draw_lib.Draws]:
        """The random inputs of one update."""
        config, problem = self.config, self.problem
        return {
            "reward": draw_lib.reward_steps(
                generator,
                state.replay,
                (self.rounds, self.every),
                config.reward.batch,
                problem.skill_dim,
                config.reward.latent_dim,
                config.reward.kl_critics,
                problem.replay_recent,
                problem.replay_recent_fraction,
            ),
            "skillset": draw_lib.skillset_steps(
                generator,
                (self.rounds,),
                config.policy.batch,
                problem.skill_dim,
                config.reward.latent_dim,
            ),
        }

    def update(self, state: State, draws: dict[str, draw_lib.Draws]) -> steps.Metrics:
        """One phase 2: ``rounds`` x (``every`` reward-function steps, one skillset step)."""
        rows = []
        for index in range(self.rounds):
            reward_metrics = self.reward_functions.round(state, draw_lib.at(draws["reward"], index))
            state.theta, state.log_side, self.skillset_opts, skill_metrics = self.skillset_step(
                state.nets,
                state.theta,
                state.log_side,
                self.skillset_opts,
                draw_lib.at(draws["skillset"], index),
            )
            rows.append({**reward_metrics, **skill_metrics})
        return steps.mean_metrics(rows)
