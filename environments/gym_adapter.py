"""``gym:ENV_ID``: a Gymnasium environment as an opeb :class:`~environments.base.Environment`.

Each skill's open-loop action is executed from a single start state: every sub-environment of a
Gymnasium vector environment is reset with the same fixed seed (``reset`` twice must give the
same observation, else the adapter refuses the environment), then ``step`` is called ``n`` times
with the skill's primitive actions, a batch of skills at a time. ``s_n`` is the last observation;
an episode that terminates (or is truncated) early keeps the observation it ended in, and the
steps the vector environment takes after it are discarded. Every one of the ``n`` steps of every
skill is counted.

Options (``gym:ENV_ID?key=value&...``):

- ``n``: primitive steps per skill (default 5), so ``action_dim = n x`` the action space's size;
- ``skill_dim``: dimension of the skill cube (default 2);
- ``seed``: the reset seed that fixes the start state (default 0);
- ``envs``: sub-environments of the vector environment (default 256);
- ``action_noise``: std of Gaussian noise added to every primitive action, as a fraction of the
  action space's half-width, before clipping to its bounds (default 0: the actions as given);
- any other key is passed to ``gymnasium.make`` (e.g. ``goal_velocity=0.1``).

Primitive bounds are the action space's (a ``Box`` with finite bounds); the observation space
must be a flat ``Box``. The ground truth drawn in figures is the observation itself, framed by the
observation space's bounds where they are finite.

Choices where the issue is silent: transition randomness stays an explicit noise input, as for
the built-in tasks. Each skill draws an integer ``seed`` noise; after the reset its
sub-environment's random generator is re-seeded with it, so the same noise gives the same ``s_n``
(and a deterministic environment ignores it), while the start state stays the one of the reset
seed. ``action_noise`` exists because in a deterministic environment ``I(Z; S_n)`` of any
one-to-one skillset is unbounded, and the measured nats would only tell how sharp the evaluation
posterior can get; actuation noise (``four-rooms`` has ``0.003 xi`` per step) gives the task a
finite capacity. Its draws are the noise ``xi`` ``[n, action size]``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from array_api_compat import array_namespace, device

from environments.base import Environment, NoiseSpec, NonFiniteActionError
from environments.plugins import GYM_PREFIX, EnvironmentSpecError, Spec

DEFAULTS = {"n": 5, "skill_dim": 2, "seed": 0, "envs": 256}
NOISE_DEFAULT = 0.0
SEED_HIGH = 2**31 - 1
# Axis names where Gymnasium's documentation gives them (figures and `opeb envs list`).
LABELS = {
    "MountainCarContinuous-v0": ("position", "velocity"),
    "Pendulum-v1": ("cos(angle)", "sin(angle)", "angular velocity"),
}
INSTALL = "pip install 'gymnasium>=1.0'  (or: pip install -e '.[gym]')"


class GymnasiumMissingError(EnvironmentSpecError):
    """``gym:...`` was asked for but Gymnasium is not installed."""


def _gymnasium() -> Any:
    try:
        import gymnasium
    except ModuleNotFoundError:
        raise GymnasiumMissingError(
            f"gym: environments need Gymnasium, which is not installed; install it with: {INSTALL}"
        ) from None
    return gymnasium


class GymRollout:
    """The ``rollout`` of a Gymnasium environment: a vector environment stepped on the host."""

    def __init__(
        self,
        name: str,
        env_id: str,
        kwargs: dict[str, Any],
        settings: dict[str, int],
        action_noise: float = NOISE_DEFAULT,
    ):
        self.name = name
        self.action_noise = action_noise
        self.low: np.ndarray | None = None
        self.high: np.ndarray | None = None
        self.env_id = env_id
        self.kwargs = kwargs
        self.n = settings["n"]
        self.seed = settings["seed"]
        self.envs = settings["envs"]
        self.start: np.ndarray | None = None
        self._vector: Any = None

    def make(self) -> Any:
        """One plain environment (as ``gymnasium.make`` builds it, without its checker)."""
        return _gymnasium().make(self.env_id, disable_env_checker=True, **self.kwargs)

    def _vector_env(self, batch: int) -> Any:
        """The vector environment, grown (up to ``envs`` sub-environments) to fit ``batch``."""
        size = min(self.envs, max(batch, 1))
        if self._vector is None or self._vector.num_envs < size:
            from gymnasium.vector import SyncVectorEnv

            if self._vector is not None:
                self._vector.close()
            self._vector = SyncVectorEnv([self.make] * size)
        return self._vector

    def __call__(self, a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
        """Terminal observations ``[batch, 1, obs_dim]`` (twice: ``s_n`` is also the truth)."""
        xp, where = array_namespace(a), device(a)
        actions = np.asarray(a, dtype=np.float32)
        batch = actions.shape[0]
        actions = actions.reshape(batch, self.n, -1)
        if not np.all(np.isfinite(actions)):
            raise NonFiniteActionError(f"{self.name}: actions hold NaN or infinity")
        if self.action_noise > 0:
            xi = np.asarray(noise["xi"], dtype=np.float32).reshape(actions.shape)
            half = 0.5 * (self.high - self.low)
            actions = actions + self.action_noise * half * xi
        actions = np.clip(actions, self.low, self.high).astype(np.float32)
        seeds = np.asarray(noise["seed"]).reshape(batch)
        size = self._vector_env(batch).num_envs
        chunks = [
            self._run_chunk(actions[first : first + size], seeds[first : first + size])
            for first in range(0, batch, size)
        ]
        out = np.concatenate(chunks) if chunks else np.zeros((0, len(self.start)), np.float32)
        s_n = xp.asarray(out[:, None, :], device=where)
        return s_n, s_n

    def _run_chunk(self, actions: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        from gymnasium.utils import seeding

        vector, count = self._vector, len(actions)
        pad = vector.num_envs - count
        if pad:
            actions = np.concatenate([actions, np.zeros((pad, *actions.shape[1:]), np.float32)])
        obs, _ = vector.reset(seed=[self.seed] * vector.num_envs)
        if not np.array_equal(obs[:count], np.broadcast_to(self.start, obs[:count].shape)):
            raise EnvironmentSpecError(
                f"{self.name}: a reset with seed {self.seed} gave another start state than before"
            )
        for env, seed in zip(vector.envs[:count], seeds):
            env.unwrapped.np_random, _ = seeding.np_random(int(seed))
        last = np.array(obs[:count], dtype=np.float32)
        running = np.ones(count, dtype=bool)
        for t in range(self.n):
            obs, _, terminated, truncated, _ = vector.step(actions[:, t, :])
            last[running] = obs[:count][running]
            running &= ~(terminated[:count] | truncated[:count])
        return last


def make_gym_environment(spec: Spec) -> Environment:
    """The :class:`Environment` of ``gym:ENV_ID?options`` (see the module docstring)."""
    gymnasium = _gymnasium()
    env_id = spec.base.removeprefix(GYM_PREFIX)
    settings = {key: spec.options.get(key, value) for key, value in DEFAULTS.items()}
    for key, value in settings.items():
        low = 0 if key == "seed" else 1
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise EnvironmentSpecError(
                f"environment {str(spec)!r}: option {key} must be an integer >= {low}, "
                f"got {value!r}"
            )
    action_noise = spec.options.get("action_noise", NOISE_DEFAULT)
    if not isinstance(action_noise, int | float) or isinstance(action_noise, bool) or not (
        0 <= action_noise < math.inf
    ):
        raise EnvironmentSpecError(
            f"environment {str(spec)!r}: option action_noise must be a number >= 0, "
            f"got {action_noise!r}"
        )
    special = {*DEFAULTS, "action_noise"}
    kwargs = {key: value for key, value in spec.options.items() if key not in special}
    name = str(spec)
    rollout = GymRollout(name, env_id, kwargs, settings, float(action_noise))
    try:
        probe = rollout.make()
    except gymnasium.error.Error as error:
        raise EnvironmentSpecError(f"environment {name!r}: {error}") from None
    except TypeError as error:
        raise EnvironmentSpecError(
            f"environment {name!r}: gymnasium.make refused ({error})"
        ) from None
    try:
        action_space, obs_space = probe.action_space, probe.observation_space
        low, high = _bounds(name, action_space, "action")
        obs_low, obs_high = _bounds(name, obs_space, "observation", finite=False)
        first, _ = probe.reset(seed=settings["seed"])
        again, _ = probe.reset(seed=settings["seed"])
    finally:
        probe.close()
    first, again = np.asarray(first, np.float32), np.asarray(again, np.float32)
    if not np.array_equal(first, again):
        raise EnvironmentSpecError(
            f"environment {name!r}: two resets with seed {settings['seed']} gave different "
            f"observations ({first.tolist()} and {again.tolist()}); OPEB needs a single start state"
        )
    rollout.start = first
    rollout.low, rollout.high = low.astype(np.float32), high.astype(np.float32)
    noise = {"seed": NoiseSpec(shape=(), kind="integers", high=SEED_HIGH)}
    if action_noise > 0:
        noise["xi"] = NoiseSpec(shape=(settings["n"], len(low)), kind="normal")
    bounded = bool(np.all(np.isfinite(obs_low)) and np.all(np.isfinite(obs_high)))
    obs_dim = len(first)
    labels = LABELS.get(env_id, ())
    return Environment(
        name=name,
        description=f"Gymnasium {env_id}: {settings['n']} steps of {len(low)}-d actions per skill",
        n_steps=settings["n"],
        primitive_low=tuple(float(x) for x in low),
        primitive_high=tuple(float(x) for x in high),
        obs_dim=obs_dim,
        skill_dim=settings["skill_dim"],
        truth_dim=obs_dim,
        s0=tuple(float(x) for x in first),
        truth_s0=tuple(float(x) for x in first),
        noise=noise,
        rollout=rollout,
        truth_labels=labels if len(labels) == obs_dim else (),
        truth_parts=("observation",) if obs_dim <= 2 else (),
        truth_bounds=(tuple(map(float, obs_low)), tuple(map(float, obs_high))) if bounded else None,
        host_only=True,
    )


def _bounds(
    name: str, space: Any, what: str, finite: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    from gymnasium.spaces import Box

    if not isinstance(space, Box) or len(space.shape) != 1:
        raise EnvironmentSpecError(
            f"environment {name!r}: OPEB needs a flat Box {what} space, got {space}"
        )
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if finite and not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise EnvironmentSpecError(
            f"environment {name!r}: the {what} space {space} has infinite bounds"
        )
    if math.prod(space.shape) == 0:
        raise EnvironmentSpecError(f"environment {name!r}: the {what} space {space} is empty")
    return low, high
