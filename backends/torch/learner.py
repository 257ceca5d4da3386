"""The torch backend's host loop: phase 1 (execute skills) and phase 2 (one update), repeated.

The loop of ``backends/jax/learner.py``: phase 1 samples ``skills_per_phase`` skills, takes the
policy's greedy actions, checks them, runs them in the environment (its pure array-API function,
here on torch tensors) and stores ``(s0, a, s_n)``; before the update it measures the KL on those
fresh on-policy transitions beside the KL critic's prediction for the same actions. Phase 2 draws
the update's random inputs with the run's ``torch.Generator`` and hands them to the estimator's
update. Metrics, quick independent evaluations and checkpoints go through the hooks.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from backends.core import count_parameters
from backends.protocol import TrainingHooks
from backends.torch import objective, runtime
from backends.torch.networks import CANDIDATE_FEATURES
from backends.torch.pathwise import Pathwise
from backends.torch.state import State, initial_state
from environments import Environment, NonFiniteActionError, get_environment
from opeb_cli.config import (
    Config,
    policy_sizes_of,
    policy_start_input,
)


class NonFiniteTrainingError(FloatingPointError):
    """A loss, parameter or environment output became NaN or infinite."""


def make_problem(config: Config, env: Environment) -> objective.Problem:
    """The task's static shape for the objective."""
    return objective.Problem(
        policy_sizes=tuple(policy_sizes_of(config, env)),
        policy_activation=config.policy.activation,
        reward_activation=config.reward.activation,
        skill_dim=env.skill_dim,
        s0=torch.tensor(policy_start_input(env), dtype=torch.float32),
        action_low=torch.from_numpy(env.action_low),
        action_high=torch.from_numpy(env.action_high),
        kl_pessimism=config.reward.kl_pessimism,
        kl_estimator=config.reward.kl_estimator,
        latent_min_log_std=config.reward.latent_min_log_std,
        replay_recent=config.interaction.skills_per_phase,
        replay_recent_fraction=config.interaction.recent_fraction,
        image_shape=env.image_shape,
    )


def draw_noise(
    env: Environment, generator: torch.Generator, batch: int
) -> dict[str, torch.Tensor]:
    """The environment's declared noise, drawn with a torch generator."""
    out = {}
    for name, spec in env.noise.items():
        shape = (batch, *spec.shape)
        if spec.kind == "normal":
            out[name] = torch.randn(shape, generator=generator)
        elif spec.kind == "uniform":
            out[name] = torch.rand(shape, generator=generator)
        else:
            out[name] = torch.randint(0, spec.high, shape, generator=generator, dtype=torch.int32)
    return out


def make_estimator(problem: objective.Problem, config: Config, state: State) -> Any:
    if config.estimator == "pathwise":
        return Pathwise(problem, config, state)
    from backends.torch.per_parameter import PerParameter

    return PerParameter(problem, config, state)


class Learner:
    """One OPEB training run with the torch backend."""

    def __init__(self, config: Config) -> None:
        runtime.configure_threads()
        self.config = config
        self.env = get_environment(config.env)
        self.problem = make_problem(config, self.env)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.counters: dict[str, Any] = {
            "updates": 0,
            "skills_executed": 0,
            "primitive_steps": 0,
            "train_seconds": 0.0,
            "devices": runtime.describe_devices(),
        }
        self.state = initial_state(config, self.env, self.generator)
        self.estimator = make_estimator(self.problem, config, self.state)

    @property
    def n_theta(self) -> int:
        return count_parameters(self.problem.policy_sizes)

    def interact(self) -> dict[str, float]:
        """Phase 1: execute one batch of skills greedily and store the transitions."""
        state, env = self.state, self.env
        batch = self.config.interaction.skills_per_phase
        with torch.no_grad():
            u = torch.rand(batch, env.skill_dim, generator=self.generator)
            a = self.problem.actions(state.theta, torch.exp(state.log_side) * (u - 0.5))
        try:
            env.validate_actions(a.numpy())
        except NonFiniteActionError as error:
            raise NonFiniteTrainingError(
                f"update {self.counters['updates']}: the policy's actions are not finite ({error})"
            ) from None
        s_n, _ = env.execute(a, draw_noise(env, self.generator, batch))
        if not bool(torch.all(torch.isfinite(s_n))):
            raise NonFiniteTrainingError(
                f"update {self.counters['updates']}: {env.name} returned non-finite s_n"
            )
        if self.counters["skills_executed"] == 0:
            std = torch.clamp(torch.std(s_n, dim=0, correction=0), min=1e-2)
            state.obs_stats = (torch.mean(s_n, dim=0), std)
        measured = self._measure(a, s_n)
        state.replay.add(torch.tensor(env.s0, dtype=torch.float32).expand_as(s_n), a, s_n)
        self.counters["skills_executed"] += batch
        self.counters["primitive_steps"] += batch * env.n_steps
        return measured

    def _measure(self, a: torch.Tensor, s_n: torch.Tensor) -> dict[str, float]:
        cand = torch.zeros(CANDIDATE_FEATURES)
        with torch.no_grad():
            measured = objective.latent_kl(
                self.problem, self.state.nets, a, s_n, self.state.obs_stats, cand
            )
            predicted = objective.kl_critic_values(
                self.problem, self.state.nets["kl_critic"], a, cand
            )
        return {
            "kl_onpolicy_measured": float(torch.mean(measured)),
            "kl_onpolicy_predicted": float(torch.mean(predicted)),
        }

    def step(self) -> dict[str, float]:
        """One interaction phase and one update; returns that update's metrics."""
        started = time.perf_counter()
        measured = self.interact()
        draws = self.estimator.draw(self.generator, self.state)
        metrics = {
            name: float(value) for name, value in self.estimator.update(self.state, draws).items()
        }
        for name, value in metrics.items():
            if not np.isfinite(value):
                raise NonFiniteTrainingError(
                    f"update {self.counters['updates'] + 1}: {name} became {value}"
                )
        self.counters["updates"] += 1
        elapsed = time.perf_counter() - started
        return {
            **measured,
            **metrics,
            "skill_side": float(torch.exp(self.state.log_side)),
            "updates_per_second": 1.0 / max(elapsed, 1e-9),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        return self.state.to_arrays()


def train(config: Config, hooks: TrainingHooks) -> dict[str, Any]:
    """Train until the update budget is spent or the hooks ask to stop."""
    learner = Learner(config)
    log = config.logging
    started = time.perf_counter()
    while learner.counters["updates"] < config.budget.updates:
        metrics = learner.step()
        learner.counters["train_seconds"] = time.perf_counter() - started
        done = learner.counters["updates"]
        record: dict[str, Any] = {}
        if done % log.quick_eval_every == 0:
            record.update(hooks.quick_eval(learner.arrays()))
        if done % log.log_every == 0 or record or done == config.budget.updates:
            hooks.record({**learner.counters, "n_theta": learner.n_theta, **metrics, **record})
        if done % log.checkpoint_every == 0:
            hooks.checkpoint(learner.arrays(), dict(learner.counters))
        if hooks.should_stop():
            break
    hooks.checkpoint(learner.arrays(), dict(learner.counters))
    return dict(learner.counters)
