"""The torch backend's host loop: phase 1 (execute skills) and phase 2 (one update), repeated.

The loop of ``backends/jax/learner.py``: phase 1 samples ``skills_per_phase`` skills, takes the
policy's greedy actions, checks them, runs them in the environment (its pure array-API function,
here on torch tensors) and stores ``(s0, a, s_n)``; before the update it measures the KL on those
fresh on-policy transitions beside the KL critic's prediction for the same actions. Phase 2 draws
the update's random inputs with the run's ``torch.Generator`` and hands them to the estimator's
update, accepted only when every metric, parameter and optimiser state is finite. Metrics,
quick independent evaluations and checkpoints go through the hooks; a run resumes from a
checkpoint's full state (:mod:`backends.torch.resume`), written by this backend or by JAX.

The learner's tensors live on one device (:func:`backends.torch.runtime.training_device`: a GPU
when torch sees one). The run's generator, every random draw and the environment stay on the
CPU: draws are moved to the device before an update, actions are brought back to execute, so a
run draws the same numbers wherever it trains.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import torch

from backends.core import count_parameters
from backends.loop import restore_counters, run_loop
from backends.protocol import ResumeState, TrainingHooks
from backends.torch import objective, resume, runtime
from backends.torch.distributed import Ranks
from backends.torch.networks import CANDIDATE_FEATURES
from backends.torch.pathwise import Pathwise
from backends.torch.state import State, initial_state
from environments import Environment, NonFiniteActionError, get_environment
from opeb_cli.checkpoint import RNG_KEY
from opeb_cli.config import (
    Config,
    InteractionConfig,
    exploring_layout,
    policy_sizes_of,
    policy_start_input,
)


def phase_actions(
    problem: objective.Problem,
    interaction: InteractionConfig,
    theta: torch.Tensor,
    z: torch.Tensor,
    generator: torch.Generator,
) -> torch.Tensor:
    """A phase's actions for skills ``z``: the greedy skillset's for the first skills, then
    those of ``interaction.explore_groups`` skillsets ``theta + explore_scale * noise`` (fresh
    noise from ``generator``, on its device), each for an equal share of the rest.
    """
    greedy, per_group = exploring_layout(interaction)
    if per_group == 0:
        return problem.actions(theta, z)
    shape = (interaction.explore_groups, theta.shape[0])
    noise = torch.randn(shape, generator=generator, device=generator.device)
    perturbed = theta + interaction.explore_scale * noise.to(theta.device)
    explored = [
        problem.actions(theta_g, z_g)
        for theta_g, z_g in zip(perturbed, torch.split(z[greedy:], per_group), strict=True)
    ]
    return torch.cat([problem.actions(theta, z[:greedy]), *explored])


class NonFiniteTrainingError(FloatingPointError):
    """A loss, parameter or environment output became NaN or infinite."""


def make_problem(
    config: Config, env: Environment, device: torch.device | str = "cpu"
) -> objective.Problem:
    """The task's static shape for the objective, its tensors on ``device``."""
    return objective.Problem(
        policy_sizes=tuple(policy_sizes_of(config, env)),
        policy_activation=config.policy.activation,
        reward_activation=config.reward.activation,
        skill_dim=env.skill_dim,
        s0=torch.tensor(policy_start_input(env), dtype=torch.float32, device=device),
        action_low=torch.tensor(env.action_low, dtype=torch.float32, device=device),
        action_high=torch.tensor(env.action_high, dtype=torch.float32, device=device),
        kl_pessimism=config.reward.kl_pessimism,
        kl_estimator=config.reward.kl_estimator,
        kl_balance=config.reward.kl_balance,
        latent_min_log_std=config.reward.latent_min_log_std,
        replay_recent=config.interaction.skills_per_phase,
        replay_recent_fraction=config.interaction.recent_fraction,
        image_shape=env.image_shape,
    )


def draw_noise(
    env: Environment, generator: torch.Generator, batch: int
) -> dict[str, torch.Tensor]:
    """The environment's declared noise, drawn with a torch generator (on its device)."""
    out = {}
    host = generator.device
    for name, spec in env.noise.items():
        shape = (batch, *spec.shape)
        if spec.kind == "normal":
            out[name] = torch.randn(shape, generator=generator, device=host)
        elif spec.kind == "uniform":
            out[name] = torch.rand(shape, generator=generator, device=host)
        else:
            out[name] = torch.randint(
                0, spec.high, shape, generator=generator, dtype=torch.int32, device=host
            )
    return out


def to_device(draws: Any, device: torch.device) -> Any:
    """An update's draws (nested dicts of tensors) moved to ``device``."""
    if isinstance(draws, dict):
        return {name: to_device(value, device) for name, value in draws.items()}
    return draws.to(device, non_blocking=True)


def make_estimator(problem: objective.Problem, config: Config, state: State) -> Any:
    """The update of ``config.estimator``: pathwise, per-parameter or paper."""
    if config.estimator == "pathwise":
        return Pathwise(problem, config, state)
    if config.estimator == "paper":
        from backends.torch.paper import Paper

        return Paper(problem, config, state)
    from backends.torch.per_parameter import PerParameter

    return PerParameter(problem, config, state)


class Learner:
    """One OPEB training run with the torch backend."""

    def __init__(self, config: Config, device: torch.device | str | None = None) -> None:
        runtime.configure_threads()
        self.config = config
        self.device = torch.device(device) if device is not None else runtime.training_device()
        self.env = get_environment(config.env)
        self.problem = make_problem(config, self.env, self.device)
        self.generator = torch.Generator(device="cpu").manual_seed(config.seed)
        self.counters: dict[str, Any] = {
            "updates": 0,
            "skills_executed": 0,
            "primitive_steps": 0,
            "train_seconds": 0.0,
            "devices": runtime.describe_devices(Ranks.current().world, self.device),
        }
        self.state = initial_state(config, self.env, self.generator).to(self.device)
        self.estimator = make_estimator(self.problem, config, self.state)

    @property
    def n_theta(self) -> int:
        return count_parameters(self.problem.policy_sizes)

    def restore(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> str | None:
        """Continue from a checkpoint's arrays and counters (raises ``CheckpointError``).

        Returns a note when the random state could not be carried over (a JAX run's key).
        """
        resume.check_layout(arrays, self.arrays())
        self.state = State.from_arrays(arrays, self.device)
        self.estimator.load_state_arrays(self.state, arrays)
        note = resume.restore_generator(self.generator, arrays.get(RNG_KEY))
        restore_counters(self.counters, counters)
        return note

    def fresh_arrays(self, seed: int) -> dict[str, np.ndarray]:
        """The initial state of this config trained with ``seed`` (a restart's,
        :mod:`backends.restart`), in the checkpoint layout."""
        return Learner(self.config.model_copy(update={"seed": seed}), self.device).arrays()

    def interact(self) -> dict[str, float]:
        """Phase 1: execute one batch of skills (greedily, or some by perturbed skillsets)."""
        state, env = self.state, self.env
        batch = self.config.interaction.skills_per_phase
        host = self.generator.device
        with torch.no_grad():
            u = torch.rand(batch, env.skill_dim, generator=self.generator, device=host)
            z = torch.exp(state.log_side) * (u.to(self.device) - 0.5)
            a = phase_actions(self.problem, self.config.interaction, state.theta, z, self.generator)
        a_host = a.cpu()
        try:
            env.validate_actions(a_host.numpy())
        except NonFiniteActionError as error:
            raise NonFiniteTrainingError(
                f"update {self.counters['updates'] + 1}: the policy's actions are not finite "
                f"({error})"
            ) from None
        with torch.device(host):  # the environment's own constants are made on the host too
            s_n, _ = env.execute(a_host, draw_noise(env, self.generator, batch))
        s_n = s_n.to(self.device)
        if not bool(torch.all(torch.isfinite(s_n))):
            raise NonFiniteTrainingError(
                f"update {self.counters['updates'] + 1}: {env.name} returned non-finite s_n"
            )
        if self.counters["skills_executed"] == 0:
            std = torch.clamp(torch.std(s_n, dim=0, correction=0), min=1e-2)
            state.obs_stats = (torch.mean(s_n, dim=0), std)
        measured = self._measure(a, s_n)
        s0 = torch.tensor(env.s0, dtype=torch.float32, device=self.device)
        state.replay.add(s0.expand_as(s_n), a, s_n)
        self.counters["skills_executed"] += batch
        self.counters["primitive_steps"] += batch * env.n_steps
        return measured

    def _measure(self, a: torch.Tensor, s_n: torch.Tensor) -> dict[str, float]:
        # The on-policy KL is measured on the greedy skills only, the ones the reward scores.
        greedy = exploring_layout(self.config.interaction)[0]
        a, s_n = a[:greedy], s_n[:greedy]
        cand = torch.zeros(CANDIDATE_FEATURES, device=self.device)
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
        draws = to_device(self.estimator.draw(self.generator, self.state), self.device)
        metrics = {
            name: float(value) for name, value in self.estimator.update(self.state, draws).items()
        }
        update = self.counters["updates"] + 1
        for name, value in {**measured, **metrics}.items():
            if not np.isfinite(value):
                raise NonFiniteTrainingError(f"update {update}: {name} became {value}")
        self._check_finite(update)
        self.counters["updates"] += 1
        elapsed = time.perf_counter() - started
        row = {
            **measured,
            **metrics,
            "skill_side": float(torch.exp(self.state.log_side)),
            "updates_per_second": 1.0 / max(elapsed, 1e-9),
        }
        ranks = Ranks.current()
        return row if ranks.world == 1 else ranks.mean(row)

    def _check_finite(self, update: int) -> None:
        """Raise when a parameter or optimiser state holds NaN or infinity (one norm each)."""
        tensors = {
            "policy.theta": self.state.theta,
            "skill_side.log_side": self.state.log_side,
            **{
                f"reward.{name}.{index}.{part}": tensor
                for name, layers in self.state.nets.items()
                for index, layer in enumerate(layers)
                for part, tensor in zip(("weight", "bias"), layer)
            },
        }
        norms = torch.stack(torch._foreach_norm(list(tensors.values())))
        if not bool(torch.all(torch.isfinite(norms))):
            name = list(tensors)[int(torch.argmin(torch.isfinite(norms).int()))]
            raise NonFiniteTrainingError(f"update {update}: {name} became NaN or infinite")
        moments = self.estimator.moments()
        if moments and not bool(torch.all(torch.isfinite(torch.stack(
            torch._foreach_norm(moments)
        )))):
            for name, value in self.estimator.state_arrays(self.state).items():
                if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                    raise NonFiniteTrainingError(
                        f"update {update}: {name} became NaN or infinite"
                    )

    def arrays(self) -> dict[str, np.ndarray]:
        """The full state in the checkpoint layout: parameters, replay, optimisers, random state."""
        return {
            **self.state.to_arrays(),
            **self.estimator.state_arrays(self.state),
            RNG_KEY: resume.generator_to_array(self.generator),
        }


def train(
    config: Config, hooks: TrainingHooks, resume_from: ResumeState | None = None
) -> dict[str, Any]:
    """Train until the update budget is spent or the hooks ask to stop; from a checkpoint if
    ``resume_from`` is given."""
    learner = Learner(config)
    if resume_from is not None:
        note = learner.restore(resume_from.arrays, resume_from.counters)
        if note is not None:
            warnings.warn(f"resuming from {note}", RuntimeWarning, stacklevel=2)
    ranks = Ranks.current()
    agree = None if ranks.world == 1 else ranks.agree
    return run_loop(learner, config, hooks, resumed=resume_from is not None, agree=agree)
