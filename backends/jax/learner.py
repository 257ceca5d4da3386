"""The JAX backend's host loop: phase 1 (execute skills) and phase 2 (one jitted update), repeated.

Phase 1 samples ``skills_per_phase`` skills, takes the policy's greedy actions, checks them, runs
them in the environment (its pure function, jitted on the device) and stores ``(s0, a, s_n)``.
Before the update it also measures the KL on those fresh on-policy transitions and the KL
critic's prediction for the same actions, the honest check of the critic. Phase 2 is the
estimator's jitted update, accepted only when every loss and every parameter and optimiser
state it returns is finite. Metrics, quick independent evaluations and checkpoints go through the
hooks the CLI hands in; a run resumes from a checkpoint's full state (:mod:`backends.jax.state`)
and continues exactly as the uninterrupted run would.
"""

from __future__ import annotations

import hashlib
import time
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from backends import policy_init
from backends.core import count_parameters
from backends.jax import networks, objective, pathwise, replay, sharding
from backends.jax import state as state_io
from backends.jax.networks import CANDIDATE_FEATURES
from backends.loop import restore_counters, run_loop
from backends.protocol import ResumeState, TrainingHooks
from environments import Environment, NonFiniteActionError, get_environment
from opeb_cli.checkpoint import RNG_KEY, CheckpointError
from opeb_cli.config import (
    Config,
    InteractionConfig,
    abstraction_encoder_sizes,
    abstraction_keypoint_sizes,
    exploring_layout,
    policy_sizes_of,
    policy_start_input,
)

COPIES_ESTIMATORS = ("per-parameter", "paper")  # the estimators with a copies axis


class NonFiniteTrainingError(FloatingPointError):
    """A loss, parameter or environment output became NaN or infinite."""


def describe_devices() -> str:
    """The device JAX trains on without a mesh, for the record: ``1 x cpu`` (``(2 processes)``
    added when several processes each compute the same update)."""
    return sharding.describe(jax.devices()[:1])


def copies_mesh(config: Config, devices: list[Any] | None = None) -> sharding.CopiesMesh | None:
    """The mesh the per-parameter copies are spread over: ``devices`` (default: all visible
    devices) when there are several (per-parameter and paper estimators); ``None`` with one
    device, and for the pathwise estimator, which has no copies axis (every process then
    computes the same update on its first device)."""
    devices = jax.devices() if devices is None else devices
    if config.estimator not in COPIES_ESTIMATORS or len(devices) == 1:
        return None
    return sharding.CopiesMesh.over(devices)


def make_problem(config: Config, env: Environment) -> objective.Problem:
    return objective.Problem(
        policy_sizes=tuple(policy_sizes_of(config, env)),
        policy_activation=config.policy.activation,
        reward_activation=config.reward.activation,
        skill_dim=env.skill_dim,
        s0=policy_start_input(env),
        action_low=tuple(float(x) for x in env.action_low),
        action_high=tuple(float(x) for x in env.action_high),
        kl_pessimism=config.reward.kl_pessimism,
        kl_estimator=config.reward.kl_estimator,
        kl_balance=config.reward.kl_balance,
        latent_min_log_std=config.reward.latent_min_log_std,
        replay_recent=config.interaction.skills_per_phase,
        replay_recent_fraction=config.interaction.recent_fraction,
        image_shape=env.image_shape,
    )


def draw_noise(env: Environment, key: jax.Array, batch: int) -> dict[str, jax.Array]:
    """The environment's declared noise for ``batch`` skills, drawn with a JAX key."""
    out = {}
    for (name, spec), k in zip(env.noise.items(), jax.random.split(key, len(env.noise))):
        shape = (batch, *spec.shape)
        if spec.kind == "normal":
            out[name] = jax.random.normal(k, shape)
        elif spec.kind == "uniform":
            out[name] = jax.random.uniform(k, shape)
        else:
            out[name] = jax.random.randint(k, shape, 0, spec.high)
    return out


def phase_actions(
    problem: objective.Problem,
    interaction: InteractionConfig,
    theta: jax.Array,
    z: jax.Array,
    key: jax.Array | None,
) -> jax.Array:
    """A phase's actions for skills ``z``: the greedy skillset's for the first skills, then
    those of ``interaction.explore_groups`` skillsets ``theta + explore_scale * noise`` (one
    fresh noise from ``key`` each), each for an equal share of the rest (``exploring_layout``).
    """
    greedy, per_group = exploring_layout(interaction)
    if per_group == 0:
        return problem.actions(theta, z)
    groups = interaction.explore_groups
    noise = jax.random.normal(key, (groups, theta.shape[0]))
    explored = jax.vmap(problem.actions)(
        theta + interaction.explore_scale * noise, z[greedy:].reshape(groups, per_group, -1)
    )
    return jnp.concatenate(
        [problem.actions(theta, z[:greedy]), explored.reshape(groups * per_group, -1)]
    )


class Learner:
    """One OPEB training run with the JAX backend (on ``devices``, default: all visible)."""

    def __init__(self, config: Config, devices: list[Any] | None = None) -> None:
        self.config = config
        self.devices = devices
        self.env = get_environment(config.env)
        self.problem = make_problem(config, self.env)
        self.mesh = copies_mesh(config, devices)
        if config.estimator == "pathwise":
            self.update, init_opt = pathwise.make_update(self.problem, config)
        elif config.estimator == "paper":
            from backends.jax import paper

            self.update, init_opt = paper.make_update(self.problem, config, self.mesh)
        else:
            from backends.jax import per_parameter

            self.update, init_opt = per_parameter.make_update(self.problem, config, self.mesh)
        self.key = jax.random.PRNGKey(config.seed)
        self.counters = {
            "updates": 0,
            "skills_executed": 0,
            "primitive_steps": 0,
            "train_seconds": 0.0,
            "devices": describe_devices() if self.mesh is None else self.mesh.describe(),
        }
        self.state = self._place(self._initial_state(init_opt))
        self.key = self._place(self.key)
        self._finite_names, self._all_finite = state_io.make_finite_check(self.state)
        self._act = self._jit(self._act_fn)
        # A host-only environment (the Gymnasium adapter) runs outside jit, on the host.
        self._execute = (
            (lambda a, noise: self._place(self.env.execute(a, noise)))
            if self.env.host_only
            else self._jit(self.env.execute)
        )
        self._store_and_measure = self._jit(self._store_and_measure_fn)

    def _place(self, tree: Any) -> Any:
        """With a mesh, ``tree`` replicated on all its devices; else ``tree`` as it is."""
        return tree if self.mesh is None else self.mesh.place(tree)

    def _jit(self, fn: Any) -> Any:
        if self.mesh is None:
            return jax.jit(fn)
        return jax.jit(fn, out_shardings=self.mesh.replicated)

    @property
    def n_theta(self) -> int:
        return count_parameters(self.problem.policy_sizes)

    def restore(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> str | None:
        """Continue from a checkpoint's arrays and counters (raises ``CheckpointError``).

        Returns a note when the random state could not be carried over (a torch run's generator
        state: the key is then derived from it, deterministic but another stream).
        """
        self.state = self._place(state_io.arrays_to_state(self.state, arrays))
        key, note = key_from_checkpoint(arrays.get(RNG_KEY))
        self.key = self._place(jnp.asarray(key))
        restore_counters(self.counters, counters)
        return note

    def fresh_arrays(self, seed: int) -> dict[str, np.ndarray]:
        """The initial state of this config trained with ``seed`` (a restart's,
        :mod:`backends.restart`), in the checkpoint layout."""
        return Learner(self.config.model_copy(update={"seed": seed}), self.devices).arrays()

    def _next_key(self) -> jax.Array:
        self.key, key = jax.random.split(self.key)
        return key

    def _initial_state(self, init_opt) -> dict:
        config, env = self.config, self.env
        k_policy, k_nets = jax.random.split(self._next_key())
        layers = networks.init_mlp(
            k_policy, list(self.problem.policy_sizes), config.policy.init_scale
        )
        theta = jnp.concatenate([jnp.concatenate([w.ravel(), b]) for w, b in layers])
        if config.policy.centre_outputs:
            theta = jnp.asarray(
                policy_init.centred_policy(
                    np.asarray(theta),
                    self.problem.policy_sizes,
                    np.asarray(self.problem.s0, np.float32),
                    config.skill_side.initial,
                    config.policy.activation,
                )
            )
        nets = networks.init_reward_networks(
            k_nets,
            env.action_dim,
            env.obs_dim,
            env.skill_dim,
            config.reward.latent_dim,
            config.reward.hidden,
            config.reward.kl_critics,
            abstraction_encoder_sizes(env),
            abstraction_keypoint_sizes(env, config),
        )
        log_side = jnp.asarray(np.log(config.skill_side.initial), jnp.float32)
        capacity = config.interaction.replay_capacity
        return {
            "theta": theta,
            "log_side": log_side,
            "nets": nets,
            "replay": replay.empty(capacity, env.obs_dim, env.action_dim),
            "obs_stats": (jnp.zeros(env.obs_dim), jnp.ones(env.obs_dim)),
            **init_opt(nets, theta, log_side),
        }

    def _act_fn(self, theta, log_side, key):
        # The key is split only when exploring, so a greedy run keeps its random stream.
        explores = exploring_layout(self.config.interaction)[1] > 0
        k_u, k_explore = jax.random.split(key) if explores else (key, None)
        u = jax.random.uniform(k_u, (self.config.interaction.skills_per_phase, self.env.skill_dim))
        z = jnp.exp(log_side) * (u - 0.5)
        return phase_actions(self.problem, self.config.interaction, theta, z, k_explore)

    def _store_and_measure_fn(self, state, a, s_n):
        # The on-policy KL is measured on the greedy skills only, the ones the reward scores.
        cand = jnp.zeros((CANDIDATE_FEATURES,))
        greedy = exploring_layout(self.config.interaction)[0]
        measured = objective.latent_kl(
            self.problem, state["nets"], a[:greedy], s_n[:greedy], state["obs_stats"], cand
        )
        predicted = objective.kl_critic_values(
            self.problem, state["nets"]["kl_critic"], a[:greedy], cand
        )
        s0 = jnp.broadcast_to(jnp.asarray(self.env.s0, jnp.float32), s_n.shape)
        buffer = replay.add(state["replay"], s0, a, s_n)
        return {**state, "replay": buffer}, {
            "kl_onpolicy_measured": jnp.mean(measured),
            "kl_onpolicy_predicted": jnp.mean(predicted),
        }

    def interact(self) -> dict[str, float]:
        """Phase 1: execute one batch of skills (greedily, or some by perturbed skillsets)."""
        a = self._act(self.state["theta"], self.state["log_side"], self._next_key())
        a_host = np.asarray(a)
        try:
            self.env.validate_actions(a_host)
        except NonFiniteActionError as error:
            raise NonFiniteTrainingError(
                f"update {self.counters['updates'] + 1}: the policy's actions are not finite "
                f"({error})"
            ) from None
        noise = draw_noise(self.env, self._next_key(), a.shape[0])
        s_n, _ = self._execute(a, noise)
        if not bool(jnp.all(jnp.isfinite(s_n))):
            raise NonFiniteTrainingError(
                f"update {self.counters['updates'] + 1}: {self.env.name} returned non-finite s_n"
            )
        if self.counters["skills_executed"] == 0:
            mean = jnp.mean(s_n, axis=0)
            std = jnp.maximum(jnp.std(s_n, axis=0), 1e-2)
            self.state = {**self.state, "obs_stats": (mean, std)}
        self.state, measured = self._store_and_measure(self.state, a, s_n)
        self.counters["skills_executed"] += int(a.shape[0])
        self.counters["primitive_steps"] += int(a.shape[0]) * self.env.n_steps
        return {name: float(value) for name, value in measured.items()}

    def step(self) -> dict[str, float]:
        """One interaction phase and one update; returns that update's metrics."""
        started = time.perf_counter()
        measured = self.interact()
        state, metrics = self.update(self.state, self._next_key())
        metrics = {name: float(value) for name, value in metrics.items()}
        update = self.counters["updates"] + 1
        for name, value in {**measured, **metrics}.items():
            if not np.isfinite(value):
                raise NonFiniteTrainingError(f"update {update}: {name} became {value}")
        finite = np.asarray(self._all_finite(state))
        if not finite.all():
            name = self._finite_names[int(np.argmin(finite))]
            raise NonFiniteTrainingError(f"update {update}: {name} became NaN or infinite")
        self.state = state
        self.counters["updates"] += 1
        elapsed = time.perf_counter() - started
        return {
            **measured,
            **metrics,
            "skill_side": float(np.exp(self.state["log_side"])),
            "updates_per_second": 1.0 / max(elapsed, 1e-9),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The full state in the checkpoint layout: parameters, replay, optimisers, random key."""
        return {**state_io.state_to_arrays(self.state), RNG_KEY: np.asarray(self.key)}


def train(
    config: Config, hooks: TrainingHooks, resume: ResumeState | None = None
) -> dict[str, Any]:
    """Train until the update budget is spent or the hooks ask to stop; from ``resume`` if given."""
    learner = Learner(config)
    if resume is not None:
        note = learner.restore(resume.arrays, resume.counters)
        if note is not None:
            warnings.warn(f"resuming from {note}", RuntimeWarning, stacklevel=2)
    return run_loop(learner, config, hooks, resumed=resume is not None, agree=agree_on_stop())


def key_from_checkpoint(key: np.ndarray | None) -> tuple[np.ndarray, str | None]:
    """The JAX key (uint32 ``[2]``) to continue from a checkpoint's ``state.rng_key``.

    A JAX run's key continues as it is. A torch run's generator state (uint8) cannot become the
    stream JAX would have drawn, so the key is the first 8 bytes of its SHA-256, with a note.
    """
    if key is None:
        raise CheckpointError(
            f"the checkpoint lacks {RNG_KEY!r}, the random state: it can be evaluated but not "
            "resumed"
        )
    if key.dtype == np.uint32 and key.shape == (2,):
        return np.asarray(key), None
    if key.dtype == np.uint8 and key.ndim == 1:
        digest = hashlib.sha256(np.ascontiguousarray(key).tobytes()).digest()
        derived = np.frombuffer(digest[:8], dtype=np.uint32).copy()
        return derived, "a torch generator state: the JAX key is derived from it"
    raise CheckpointError(
        f"checkpoint array {RNG_KEY!r} is {key.dtype}{list(key.shape)}: neither a JAX key "
        "(uint32[2]) nor torch's generator state"
    )


def agree_on_stop() -> Callable[[bool], bool] | None:
    """With several processes, process 0's stop decision for all of them; else ``None``."""
    if jax.process_count() == 1:
        return None
    from jax.experimental import multihost_utils

    return lambda stop: bool(multihost_utils.broadcast_one_to_all(np.int32(stop)))
