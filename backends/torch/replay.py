"""The replay buffer ``beta`` of ``(s0, a, s_n)`` transitions: a fixed-size FIFO ring of tensors.

The same ring as the JAX backend's (``replay.*`` arrays in ``run.ckpt``). Sampling is split in
two: :meth:`Replay.sample_indices` draws which transitions (with the caller's generator), and
indexing the tensors gathers them, so an update can be handed its replay batch explicitly.
The ring lives on the learner's device; the indices are drawn on the CPU (the run's generator)
and moved with the rest of an update's draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from backends.torch.networks import from_numpy, to_numpy


@dataclass
class Replay:
    """Room for ``capacity`` transitions, ``size`` stored, the next written at ``cursor``."""

    s0: torch.Tensor
    a: torch.Tensor
    s_n: torch.Tensor
    size: int = 0
    cursor: int = 0

    @classmethod
    def empty(
        cls, capacity: int, obs_dim: int, action_dim: int, device: torch.device | str = "cpu"
    ) -> Replay:
        return cls(
            torch.zeros(capacity, obs_dim, device=device),
            torch.zeros(capacity, action_dim, device=device),
            torch.zeros(capacity, obs_dim, device=device),
        )

    def to(self, device: torch.device) -> Replay:
        """The same ring on ``device``."""
        return Replay(
            self.s0.to(device), self.a.to(device), self.s_n.to(device), self.size, self.cursor
        )

    @property
    def capacity(self) -> int:
        return self.a.shape[0]

    def add(self, s0: torch.Tensor, a: torch.Tensor, s_n: torch.Tensor) -> None:
        """Append a batch of transitions, overwriting the oldest ones when full."""
        batch = a.shape[0]
        index = (self.cursor + torch.arange(batch, device=self.a.device)) % self.capacity
        self.s0[index] = s0
        self.a[index] = a
        self.s_n[index] = s_n
        self.size = min(self.size + batch, self.capacity)
        self.cursor = (self.cursor + batch) % self.capacity

    def sample_indices(
        self,
        generator: torch.Generator,
        shape: tuple[int, ...],
        recent: int = 0,
        recent_fraction: float = 0.0,
    ) -> torch.Tensor:
        """Indices of stored transitions with ``shape``.

        Each comes, with probability ``recent_fraction``, from the newest ``recent`` transitions,
        and otherwise uniformly from all stored ones.
        """
        size = max(self.size, 1)
        host = generator.device
        index = torch.randint(0, size, shape, generator=generator, device=host)
        if recent > 0 and recent_fraction > 0.0:
            back = torch.randint(0, min(recent, size), shape, generator=generator, device=host)
            newest = (self.cursor - 1 - back) % self.capacity
            pick = torch.rand(shape, generator=generator, device=host) < recent_fraction
            index = torch.where(pick, newest, index)
        return index

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The checkpoint's ``replay.*`` arrays."""
        return {
            "replay.s0": to_numpy(self.s0),
            "replay.a": to_numpy(self.a),
            "replay.s_n": to_numpy(self.s_n),
            "replay.size": np.asarray(self.size, np.int32),
            "replay.cursor": np.asarray(self.cursor, np.int32),
        }

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], device: torch.device | str = "cpu"
    ) -> Replay:
        return cls(
            from_numpy(arrays["replay.s0"], device),
            from_numpy(arrays["replay.a"], device),
            from_numpy(arrays["replay.s_n"], device),
            int(arrays["replay.size"]),
            int(arrays["replay.cursor"]),
        )
