"""Several training seeds of one config as one state stacked on a leading seed axis.

Each seed starts as its own :class:`~backends.jax.learner.Learner` would (built, or restored from
its checkpoint, by that class), so its parameters, replay buffer, optimiser state and PRNG key are
exactly those of ``opeb train --seed N``. Then the seeds' states and keys are stacked, and one
jitted function, ``jax.vmap``-ed over the seed axis, does a whole step for all of them: split the
key as the single learner does, act, draw the environment's noise, execute (the environment's
pure function), take the observation statistics on the first phase, store in replay, measure the
on-policy KL and run the estimator's update (as PureJaxRL vectorises its seeds).

The host then checks each seed as the single learner does (finite actions, ``s_n``, metrics and
state) and advances only the seeds that passed: :meth:`SeedStack.step` returns one result per
seed, metrics or the error that ends that seed, and :meth:`SeedStack.keep` drops seeds from the
stack (a stopped or failed seed). The computations are those of the single learner, batched, so
a seed's trajectory equals its single run's up to float rounding (XLA may order a batched
reduction differently); its initial state is equal exactly.

Supported: the ``pathwise`` estimator of OPEB on environments that run under ``jit``
(:func:`unsupported` says why anything else is not).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from backends.jax import state as state_io
from backends.jax.learner import Learner, NonFiniteTrainingError, draw_noise
from environments import NonFiniteActionError, get_environment
from opeb_cli.checkpoint import RNG_KEY
from opeb_cli.config import Config


def unsupported(config: Config) -> str | None:
    """Why ``config``'s seeds cannot be stacked on a seed axis here; ``None`` when they can."""
    if config.backend != "jax":
        return f"the {config.backend} backend trains one seed per process"
    if config.algo != "opeb":
        return f"the {config.algo} baseline trains one seed per process"
    if config.estimator != "pathwise":
        return f"the {config.estimator} estimator already vectorises over its copies"
    if get_environment(config.env).host_only:
        return f"{config.env} runs on the host, outside jit"
    return None


class SeedStack:
    """The seeds of ``learners`` (one config but the seed, each built or restored) as one stack.

    ``counters`` is each seed's own counter dict (its learner's), advanced by :meth:`step`.
    """

    def __init__(self, learners: list[Learner]) -> None:
        if not learners:
            raise ValueError("a seed stack needs at least one seed")
        template = learners[0]
        self.env = template.env
        self.n_theta = template.n_theta
        self.counters = [learner.counters for learner in learners]
        self.configs = [learner.config for learner in learners]
        self._devices = template.devices
        self._template_state = template.state
        self._names = state_io.leaf_names(template.state)
        self.state = _stack([learner.state for learner in learners])
        self.keys = jnp.stack([learner.key for learner in learners])
        self._finite_names, all_finite = state_io.make_finite_check(template.state)
        self._step = jax.jit(jax.vmap(_make_step(template, all_finite)))
        self._host: list[dict[str, np.ndarray]] | None = None

    def __len__(self) -> int:
        return len(self.counters)

    def step(self) -> list[dict[str, float] | NonFiniteTrainingError]:
        """One interaction phase and one update for every seed; per seed, its metrics (its
        counters advanced) or the error that ends it (its counters left as they were; its state
        is then spoilt, so the caller drops it with :meth:`keep`).
        """
        started = time.perf_counter()
        first = jnp.asarray([c["skills_executed"] == 0 for c in self.counters])
        state, keys, out = self._step(self.state, self.keys, first)
        out = jax.device_get(out)
        elapsed = time.perf_counter() - started
        results: list[dict[str, float] | NonFiniteTrainingError] = []
        for index, counters in enumerate(self.counters):
            error = self._check(index, out)
            if error is not None:
                results.append(error)
                continue
            batch = int(out["a"].shape[1])
            counters["skills_executed"] += batch
            counters["primitive_steps"] += batch * self.env.n_steps
            counters["updates"] += 1
            values = {**out["measured"], **out["metrics"]}
            results.append(
                {
                    **{name: float(value[index]) for name, value in values.items()},
                    "skill_side": float(np.exp(out["log_side"][index])),
                    "updates_per_second": 1.0 / max(elapsed, 1e-9),
                }
            )
        self.state, self.keys, self._host = state, keys, None
        return results

    def _check(self, index: int, out: dict[str, Any]) -> NonFiniteTrainingError | None:
        """The single learner's checks of one seed's step, in its order, as its error."""
        update = self.counters[index]["updates"] + 1
        try:
            self.env.validate_actions(out["a"][index])
        except NonFiniteActionError as error:
            return NonFiniteTrainingError(
                f"update {update}: the policy's actions are not finite ({error})"
            )
        if not out["s_n_finite"][index]:
            return NonFiniteTrainingError(
                f"update {update}: {self.env.name} returned non-finite s_n"
            )
        for name, value in {**out["measured"], **out["metrics"]}.items():
            if not np.isfinite(value[index]):
                return NonFiniteTrainingError(f"update {update}: {name} became {value[index]}")
        finite = out["finite"][index]
        if not finite.all():
            name = self._finite_names[int(np.argmin(finite))]
            return NonFiniteTrainingError(f"update {update}: {name} became NaN or infinite")
        return None

    def keep(self, indices: list[int]) -> None:
        """Keep only the seeds at ``indices`` (in that order); the others leave the stack."""
        if indices == list(range(len(self))):
            return
        picked = jnp.asarray(indices, dtype=jnp.int32)
        self.state = jax.tree_util.tree_map(lambda leaf: leaf[picked], self.state)
        self.keys = self.keys[picked]
        self.counters = [self.counters[index] for index in indices]
        self.configs = [self.configs[index] for index in indices]
        self._host = None

    def fresh_arrays(self, index: int, seed: int) -> dict[str, np.ndarray]:
        """Seed ``index``'s config trained with ``seed`` instead: its initial state (a
        restart's, :mod:`backends.restart`), in the checkpoint layout."""
        config = self.configs[index].model_copy(update={"seed": seed})
        return Learner(config, self._devices).arrays()

    def restore(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        """Replace seed ``index``'s state and key by ``arrays`` (the checkpoint layout)."""
        single = state_io.arrays_to_state(self._template_state, arrays)
        self.state = jax.tree_util.tree_map(
            lambda stacked, leaf: stacked.at[index].set(leaf), self.state, single
        )
        self.keys = self.keys.at[index].set(jnp.asarray(arrays[RNG_KEY], self.keys.dtype))
        self._host = None

    def arrays(self, index: int) -> dict[str, np.ndarray]:
        """Seed ``index``'s full state in the checkpoint layout (as :meth:`Learner.arrays`)."""
        if self._host is None:
            stacked = jax.device_get(jax.tree_util.tree_leaves(self.state))
            keys = np.asarray(self.keys)
            self._host = [
                {
                    **{name: np.asarray(leaf[i]) for name, leaf in zip(self._names, stacked)},
                    RNG_KEY: keys[i],
                }
                for i in range(len(self))
            ]
        return self._host[index]


def _stack(trees: list[Any]) -> Any:
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *trees)


def _make_step(learner: Learner, all_finite: Any) -> Any:
    """One seed's whole step, ``(state, key, first) -> (state, key, outputs)``, to be vmapped.

    The key is split as :class:`Learner` splits it: once for the actions, once for the noise,
    once for the update.
    """
    env = learner.env
    batch = learner.config.interaction.skills_per_phase

    def step(state: dict, key: jax.Array, first: jax.Array) -> tuple[dict, jax.Array, dict]:
        key, k_act = jax.random.split(key)
        a = learner._act_fn(state["theta"], state["log_side"], k_act)
        key, k_noise = jax.random.split(key)
        s_n, _ = env.execute(a, draw_noise(env, k_noise, batch))
        fresh = (jnp.mean(s_n, axis=0), jnp.maximum(jnp.std(s_n, axis=0), 1e-2))
        stats = jax.tree_util.tree_map(
            lambda new, old: jnp.where(first, new, old), fresh, state["obs_stats"]
        )
        state, measured = learner._store_and_measure_fn({**state, "obs_stats": stats}, a, s_n)
        key, k_update = jax.random.split(key)
        state, metrics = learner.update(state, k_update)
        return (
            state,
            key,
            {
                "a": a,
                "s_n_finite": jnp.all(jnp.isfinite(s_n)),
                "measured": measured,
                "metrics": metrics,
                "log_side": state["log_side"],
                "finite": all_finite(state),
            },
        )

    return step
