"""What the baselines share: the policy's layout, environment noise, rollouts and a policy gradient.

Every baseline learns the same skillset as OPEB, a policy ``a = pi(s0, z; theta)`` from the skill
``z`` to one open-loop action (squashed into the action bounds), so its checkpoint holds
``policy.theta`` and ``skill_side.log_side`` like OPEB's and ``opeb eval`` scores it unchanged.

VIC and GCRL train the policy by a score-function policy gradient with antithetic Gaussian
exploration: each skill is executed twice, with the policy's pre-squash output moved by
``+sigma eps`` and ``-sigma eps``; with rewards ``r+`` and ``r-`` the estimate of the gradient of
the expected reward with respect to that output is ``(r+ - r-) / (2 sigma) eps``, which is then
backpropagated through the policy network. Evaluation always runs the greedy action.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from backends import core
from backends.jax import networks
from backends.jax.learner import draw_noise
from environments import Environment
from opeb_cli.config import Config, policy_sizes_of, policy_start_input


@dataclass(frozen=True)
class Policy:
    """The skill-conditioned open-loop policy of an environment, as a pure function of ``theta``."""

    sizes: tuple[int, ...]
    activation: str
    s0: tuple[float, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]

    @classmethod
    def of(cls, config: Config, env: Environment) -> Policy:
        return cls(
            sizes=tuple(policy_sizes_of(config, env)),
            activation=config.policy.activation,
            s0=policy_start_input(env),
            low=tuple(float(x) for x in env.action_low),
            high=tuple(float(x) for x in env.action_high),
        )

    @property
    def n_theta(self) -> int:
        return core.count_parameters(self.sizes)

    def init(self, key: jax.Array, out_scale: float) -> jax.Array:
        """A flat ``theta`` with the layout :func:`backends.core.unflatten` reads."""
        layers = networks.init_mlp(key, list(self.sizes), out_scale)
        return jnp.concatenate([jnp.concatenate([w.ravel(), b]) for w, b in layers])

    def outputs(self, theta: jax.Array, z: jax.Array) -> jax.Array:
        """The network's pre-squash output for skills ``z`` ``[batch, d]``."""
        s0 = jnp.broadcast_to(jnp.asarray(self.s0, jnp.float32), (z.shape[0], len(self.s0)))
        x = jnp.concatenate([s0, z], axis=-1)
        return core.mlp_apply(core.unflatten(theta, self.sizes), x, self.activation)

    def squash(self, out: jax.Array) -> jax.Array:
        """Pre-squash outputs to actions inside the bounds, as :func:`core.policy_actions` does."""
        low, high = jnp.asarray(self.low), jnp.asarray(self.high)
        return jnp.clip(0.5 * (high + low) + 0.5 * (high - low) * jnp.tanh(out), low, high)

    def actions(self, theta: jax.Array, z: jax.Array) -> jax.Array:
        """The greedy actions, identical to what :class:`opeb_cli.skillset.Skillset` computes."""
        return self.squash(self.outputs(theta, z))


def execute(env: Environment, a: jax.Array, key: jax.Array) -> jax.Array:
    """``s_n`` of actions ``a`` executed once each in the environment with fresh noise."""
    s_n, _ = env.execute(a, draw_noise(env, key, a.shape[0]))
    return s_n


def skills(key: jax.Array, batch: int, skill_dim: int, log_side: jax.Array):
    """``batch`` skills uniform on the cube of side ``l``: the unit skills ``u`` and ``z = l u``."""
    u = jax.random.uniform(key, (batch, skill_dim)) - 0.5
    return u, jnp.exp(log_side) * u


def observation_stats(s_n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The standardisation of ``s_n`` (mean, std floored at 0.01), as OPEB's learner sets it."""
    return jnp.mean(s_n, axis=0), jnp.maximum(jnp.std(s_n, axis=0), 1e-2)


@dataclass(frozen=True)
class Exploration:
    """One antithetic exploration batch: the skills, both actions of each, and the noise."""

    out: jax.Array
    eps: jax.Array
    a_plus: jax.Array
    a_minus: jax.Array


def explore(policy: Policy, theta: jax.Array, z: jax.Array, sigma: float, key: jax.Array):
    """Both exploring actions of each skill in ``z``: pre-squash output ``+- sigma eps``."""
    out = policy.outputs(theta, z)
    eps = jax.random.normal(key, out.shape)
    return Exploration(
        out=out,
        eps=eps,
        a_plus=policy.squash(out + sigma * eps),
        a_minus=policy.squash(out - sigma * eps),
    )


def policy_gradient(
    policy: Policy,
    theta: jax.Array,
    z: jax.Array,
    batch: Exploration,
    r_plus: jax.Array,
    r_minus: jax.Array,
    sigma: float,
) -> jax.Array:
    """The antithetic score-function estimate of ``d E[r] / d theta`` (ascent direction)."""
    coefficient = jax.lax.stop_gradient((r_plus - r_minus)[:, None] / (2.0 * sigma) * batch.eps)
    return jax.grad(lambda th: jnp.mean(jnp.sum(coefficient * policy.outputs(th, z), axis=-1)))(
        theta
    )


def all_finite(*arrays: jax.Array) -> jax.Array:
    """1.0 when every entry of every array is finite, else 0.0 (a metric the host checks)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in arrays])).astype(jnp.float32)
