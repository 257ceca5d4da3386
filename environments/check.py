"""``opeb envs check``: validate an environment the way Stable-Baselines3's ``check_env`` does.

:func:`check_environment` runs the environment on a small batch of actions with NumPy and
reports one :class:`Finding` per check: sizes and start state, bounds, the noise it declares,
shapes and dtypes of ``s_n`` and the truth, finite outputs (on and far beyond the action bounds),
the same ``s_n`` for the same noise (where the environment takes noise, also different ``s_n`` is
not required), a clear :class:`~environments.base.NonFiniteActionError` for NaN actions, and for a
pure (not ``host_only``) environment the same ``s_n`` under ``jax.jit`` when JAX is installed.
A check that raises fails with the exception's message; later checks that need a working
``execute`` are then skipped.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from environments.base import Environment, NonFiniteActionError

BATCH = 16
FAR = 10.0  # actions this many half-widths beyond the bounds must still give finite outputs
JIT_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Finding:
    """The outcome of one check: its name, passed or not (``None``: skipped), and what it saw."""

    check: str
    passed: bool | None
    detail: str


class _Failed(Exception):
    """A check's own failure, with the message to report."""


def check_environment(env: Environment, seed: int = 0, jit: bool = True) -> list[Finding]:
    """Every check of the module docstring on ``env``, in order."""
    rng = np.random.default_rng(seed)
    findings: list[Finding] = []

    def run(name: str, check: Callable[[], str]) -> bool:
        try:
            findings.append(Finding(name, True, check()))
            return True
        except _Failed as failure:
            findings.append(Finding(name, False, str(failure)))
        except Exception as error:  # noqa: BLE001 (any error of an outside environment is a finding)
            findings.append(Finding(name, False, f"raised {type(error).__name__}: {error}"))
        return False

    structure = [
        run("sizes and start state", lambda: _sizes(env)),
        run("action bounds", lambda: _bounds(env)),
        run("noise", lambda: _noise(env, rng)),
    ]
    executes = all(structure) and run("shapes and dtypes", lambda: _shapes(env, rng))
    checks: list[tuple[str, Callable[[], str]]] = [
        ("finite outputs", lambda: _finite(env, rng)),
        ("same noise, same s_n", lambda: _repeatable(env, rng)),
        ("NaN actions", lambda: _nan_actions(env, rng)),
    ]
    if jit and not env.host_only:
        checks.append(("same s_n under jax.jit", lambda: _jit(env, rng)))
    for name, check in checks:
        if executes:
            run(name, check)
        else:
            findings.append(Finding(name, None, "skipped: the environment does not execute"))
    return findings


def _sizes(env: Environment) -> str:
    for name in ("n_steps", "obs_dim", "skill_dim"):
        value = getattr(env, name)
        if not isinstance(value, int) or value < 1:
            raise _Failed(f"{name} must be a positive integer, got {value!r}")
    if not isinstance(env.truth_dim, int) or env.truth_dim < 0:
        raise _Failed(f"truth_dim must be an integer >= 0, got {env.truth_dim!r}")
    if env.image_shape is None and len(env.s0) != env.obs_dim:
        raise _Failed(f"s0 has {len(env.s0)} values, obs_dim is {env.obs_dim}")
    if len(env.truth_s0) != env.truth_dim:
        raise _Failed(f"truth_s0 has {len(env.truth_s0)} values, truth_dim is {env.truth_dim}")
    if env.image_shape is not None and math.prod(env.image_shape) != env.obs_dim:
        raise _Failed(f"image_shape {env.image_shape} does not hold obs_dim {env.obs_dim} values")
    if not np.all(np.isfinite(np.asarray(env.s0, dtype=np.float64))):
        raise _Failed("s0 holds NaN or infinity")
    return (
        f"s_n {env.obs_dim}, action {env.action_dim} ({env.n_steps} steps x "
        f"{env.primitive_dim}), skill {env.skill_dim}, truth {env.truth_dim}"
    )


def _bounds(env: Environment) -> str:
    low = np.asarray(env.primitive_low, dtype=np.float64)
    high = np.asarray(env.primitive_high, dtype=np.float64)
    if low.shape != high.shape or low.size == 0:
        raise _Failed(f"primitive_low {low.shape} and primitive_high {high.shape} must match")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise _Failed("the primitive action bounds must be finite")
    if not np.all(low < high):
        raise _Failed(f"every low bound must be below its high bound: {low} and {high}")
    return f"primitive action from ({_vector(low)}) to ({_vector(high)})"


def _noise(env: Environment, rng: np.random.Generator) -> str:
    for name, spec in env.noise.items():
        if spec.kind not in ("normal", "uniform", "integers"):
            raise _Failed(f"noise {name!r} has unknown kind {spec.kind!r}")
        if spec.kind == "integers" and not (isinstance(spec.high, int) and spec.high >= 1):
            raise _Failed(f"integer noise {name!r} needs high >= 1, got {spec.high!r}")
    drawn = env.sample_noise(rng, 2)
    shapes = ", ".join(
        f"{name} {list(value.shape[1:]) or 'one value'}" for name, value in drawn.items()
    )
    return f"per skill: {shapes}" if drawn else "none: the environment is deterministic"


def _actions(env: Environment, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    low, high = env.action_low, env.action_high
    mid, half = 0.5 * (high + low), 0.5 * (high - low)
    u = rng.uniform(-scale, scale, (BATCH, env.action_dim)).astype(np.float32)
    return (mid + half * u).astype(np.float32)


def _execute(env: Environment, a: np.ndarray, noise: dict) -> tuple[np.ndarray, np.ndarray]:
    s_n, truth = env.execute(a, noise)
    return np.asarray(s_n), np.asarray(truth)


def _shapes(env: Environment, rng: np.random.Generator) -> str:
    s_n, truth = _execute(env, _actions(env, rng), env.sample_noise(rng, BATCH))
    for what, value, dim in (("s_n", s_n, env.obs_dim), ("truth", truth, env.truth_dim)):
        if value.shape != (BATCH, dim):
            raise _Failed(f"{what} has shape {list(value.shape)}, expected [{BATCH}, {dim}]")
        if not np.issubdtype(value.dtype, np.floating):
            raise _Failed(f"{what} has dtype {value.dtype}, expected a floating type")
    return f"s_n [{BATCH}, {env.obs_dim}] {s_n.dtype}, truth [{BATCH}, {env.truth_dim}]"


def _finite(env: Environment, rng: np.random.Generator) -> str:
    for what, scale in (("within the bounds", 1.0), (f"{FAR:g}x beyond the bounds", FAR)):
        s_n, truth = _execute(env, _actions(env, rng, scale), env.sample_noise(rng, BATCH))
        bad = int(np.sum(~np.all(np.isfinite(s_n), axis=1) | ~np.all(np.isfinite(truth), axis=1)))
        if bad:
            raise _Failed(f"{bad} of {BATCH} skills with actions {what} gave NaN or infinity")
    return f"finite for actions within and {FAR:g}x beyond the bounds"


def _repeatable(env: Environment, rng: np.random.Generator) -> str:
    a, noise = _actions(env, rng), env.sample_noise(rng, BATCH)
    first, _ = _execute(env, a, noise)
    second, _ = _execute(env, a, {name: value.copy() for name, value in noise.items()})
    if not np.array_equal(first, second):
        gap = float(np.max(np.abs(first - second)))
        raise _Failed(
            f"the same actions and noise gave different s_n (by up to {gap:.3g}): the "
            "environment draws randomness of its own instead of taking it as noise"
        )
    return "identical s_n from identical actions and noise"


def _nan_actions(env: Environment, rng: np.random.Generator) -> str:
    a = _actions(env, rng)
    a[0, 0] = np.nan
    try:
        env.validate_actions(a)
    except NonFiniteActionError as error:
        message = str(error)
    else:
        raise _Failed("validate_actions accepted an action holding NaN")
    if env.host_only:
        try:
            env.execute(a, env.sample_noise(rng, BATCH))
        except NonFiniteActionError:
            pass
        else:
            raise _Failed("execute accepted an action holding NaN instead of raising")
    return f"refused with NonFiniteActionError ({message})"


def _jit(env: Environment, rng: np.random.Generator) -> str:
    try:
        import jax
        import jax.numpy as jnp
    except ModuleNotFoundError:
        return "not run: JAX is not installed"
    a, noise = _actions(env, rng), env.sample_noise(rng, BATCH)
    expected, _ = _execute(env, a, noise)
    jitted, _ = jax.jit(env.execute)(jnp.asarray(a), {k: jnp.asarray(v) for k, v in noise.items()})
    gap = float(np.max(np.abs(np.asarray(jitted) - expected)))
    if not gap <= JIT_TOLERANCE:
        raise _Failed(f"s_n under jax.jit differs from NumPy's by up to {gap:.3g}")
    return f"within {gap:.2g} of NumPy's s_n"


def _vector(values: np.ndarray) -> str:
    return ", ".join(f"{value:g}" for value in values)
