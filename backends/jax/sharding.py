"""The parameter-specific copies spread over every visible JAX device: a one-axis device mesh.

JAX sees all devices of all processes (``jax.devices()``; several processes after
``jax.distributed.initialize``). With more than one, the per-parameter estimator lays its copies
axis over a mesh with one axis, ``copies``, and runs each device's block of copies with
``jax.shard_map`` (the design card's ``pmap``: in JAX 0.10 ``jax.pmap`` is a legacy wrapper over
this same ``shard_map``). A copies count that does not divide by the device count is padded with
extra copies whose results are dropped before anything reads them. Everything else of the state
is replicated: each device holds all of it and the update's other parts compute the same values
on every device, so all processes agree on the update without exchanging it.

With one device there is no mesh and the learner runs exactly as before.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from backends.protocol import padded_copies

AXIS = "copies"


def padded(count: int, devices: int) -> int:
    """``count`` rounded up to a multiple of ``devices``."""
    return padded_copies(count, devices)


@dataclass(frozen=True)
class CopiesMesh:
    """A one-axis mesh over ``devices`` and the shardings the learner uses with it."""

    mesh: Mesh

    @classmethod
    def over(cls, devices: list[Any] | None = None) -> CopiesMesh:
        devices = jax.devices() if devices is None else devices
        return cls(Mesh(np.asarray(devices), (AXIS,)))

    @property
    def size(self) -> int:
        return int(self.mesh.devices.size)

    def describe(self) -> str:
        """The mesh's devices, for the checkpoint's counters (:func:`describe`)."""
        return describe(list(self.mesh.devices.flat))

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    def place(self, tree: Any) -> Any:
        """Every leaf of ``tree`` replicated on all devices of the mesh (all processes included:
        the values must be the same in every process, as they are for the same seed)."""
        return jax.device_put(jax.tree_util.tree_map(np.asarray, tree), self.replicated)

    def over_copies(self, fn: Callable, copy_args: int) -> Callable:
        """``fn`` run per device on its block of copies: its first ``copy_args`` arguments and
        every output carry the copies on axis 0 (split over the mesh), the other arguments are
        replicated."""
        copies = PartitionSpec(AXIS)

        def wrapped(*args):
            specs = tuple(
                copies if index < copy_args else PartitionSpec() for index in range(len(args))
            )
            return jax.shard_map(
                fn, mesh=self.mesh, in_specs=specs, out_specs=copies, check_vma=False
            )(*args)

        return wrapped


def pad_copies(tree: Any, count: int, axis: int = 0) -> Any:
    """Every leaf of ``tree`` grown to ``count`` entries along ``axis`` by repeating its first
    entries (padded copies compute something harmless; their results are dropped)."""

    def grow(x):
        have = x.shape[axis]
        if have == count:
            return x
        reps = jnp.take(x, jnp.arange(count - have) % have, axis=axis)
        return jnp.concatenate([x, reps], axis=axis)

    return jax.tree_util.tree_map(grow, tree)


def describe(devices: list[Any] | None = None) -> str:
    """The devices, for the checkpoint's counters: ``4 x cpu``, ``8 x gpu (2 processes)``."""
    devices = jax.devices() if devices is None else devices
    text = f"{len(devices)} x {devices[0].platform}"
    processes = jax.process_count()
    return text if processes == 1 else f"{text} ({processes} processes)"
