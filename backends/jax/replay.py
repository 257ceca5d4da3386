"""The replay buffer ``beta`` of ``(s0, a, s_n)`` transitions: a fixed-size FIFO ring on device.

Pure functions over a small dict pytree, so adding and sampling run inside ``jax.jit``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def empty(capacity: int, obs_dim: int, action_dim: int) -> dict:
    """A buffer with room for ``capacity`` transitions, holding none."""
    return {
        "s0": jnp.zeros((capacity, obs_dim), jnp.float32),
        "a": jnp.zeros((capacity, action_dim), jnp.float32),
        "s_n": jnp.zeros((capacity, obs_dim), jnp.float32),
        "size": jnp.zeros((), jnp.int32),
        "cursor": jnp.zeros((), jnp.int32),
    }


def add(buffer: dict, s0: jax.Array, a: jax.Array, s_n: jax.Array) -> dict:
    """Append a batch of transitions, overwriting the oldest ones when full."""
    capacity = buffer["a"].shape[0]
    batch = a.shape[0]
    index = (buffer["cursor"] + jnp.arange(batch)) % capacity
    return {
        "s0": buffer["s0"].at[index].set(s0),
        "a": buffer["a"].at[index].set(a),
        "s_n": buffer["s_n"].at[index].set(s_n),
        "size": jnp.minimum(buffer["size"] + batch, capacity),
        "cursor": (buffer["cursor"] + batch) % capacity,
    }


def sample(
    buffer: dict,
    key: jax.Array,
    shape: tuple[int, ...],
    recent: int = 0,
    recent_fraction: float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """``(a, s_n)`` of stored transitions with leading ``shape``.

    Each draw comes, with probability ``recent_fraction``, from the newest ``recent``
    transitions, and otherwise uniformly from all stored ones.
    """
    k_old, k_new, k_pick = jax.random.split(key, 3)
    size = jnp.maximum(buffer["size"], 1)
    index = jax.random.randint(k_old, shape, 0, size)
    if recent > 0 and recent_fraction > 0.0:
        capacity = buffer["a"].shape[0]
        back = jax.random.randint(k_new, shape, 0, jnp.minimum(recent, size))
        newest = (buffer["cursor"] - 1 - back) % capacity
        index = jnp.where(jax.random.uniform(k_pick, shape) < recent_fraction, newest, index)
    return buffer["a"][index], buffer["s_n"][index]
