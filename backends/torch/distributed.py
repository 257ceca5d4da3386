"""The torch backend over several processes (``torchrun`` ranks): each owns a block of copies.

Every rank holds the whole learner state and computes the same interaction phase, shared
reward-function steps and skillset step from the same seed, so they stay equal without
exchanging them. Only the parameter-specific copies are split: rank ``r`` computes the
contiguous block ``copy_blocks(copies, world)[r]`` (:func:`backends.protocol.copy_blocks`; a
short block is padded to the common size with repeats of copies whose results are dropped), and
an all-gather gives every rank all copies' inner critics and metrics. Every rank draws the
random inputs of all copies, so its generator and the values of its block are those of a
single-process run. The metrics of an update are averaged over the ranks, and rank 0's decision
to stop is broadcast, so all ranks stop after the same update.

The process group, started by :mod:`opeb_cli.distributed`, is NCCL when the ranks' learners live
on GPUs (one GPU per rank) and gloo when they live on the CPU; every collective here works on
tensors of the group's device.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist

from backends.protocol import copy_blocks, padded_copies


@dataclass(frozen=True)
class Ranks:
    """This process's ``rank`` of ``world``."""

    rank: int = 0
    world: int = 1

    @classmethod
    def current(cls) -> Ranks:
        """The process group's rank and size (one rank when none was started)."""
        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size())
        return cls()

    @property
    def device(self) -> torch.device:
        """Where the group's collectives take their tensors: this rank's GPU under NCCL."""
        if self.world > 1 and dist.get_backend() == "nccl":
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")

    def block(self, count: int) -> tuple[int, int]:
        """The copies ``[start, stop)`` this rank owns."""
        return copy_blocks(count, self.world)[self.rank]

    def block_indices(self, count: int) -> torch.Tensor:
        """The indices of the copies this rank computes, padding included (padded entries
        repeat real copies, counted from the first, and are dropped by :meth:`gather`)."""
        size = padded_copies(count, self.world) // self.world
        return (torch.arange(size, device=self.device) + self.rank * size) % count

    def gather(self, tensor: torch.Tensor, count: int, dim: int = 0) -> torch.Tensor:
        """Every rank's block of ``tensor`` (along ``dim``), in rank order, padding dropped."""
        parts = [torch.empty_like(tensor) for _ in range(self.world)]
        dist.all_gather(parts, tensor.contiguous())
        return torch.cat(parts, dim).narrow(dim, 0, count)

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """``values`` averaged over the ranks (float64)."""
        names = sorted(values)
        tensor = torch.tensor(
            [values[name] for name in names], dtype=torch.float64, device=self.device
        )
        dist.all_reduce(tensor)
        return {name: float(value) / self.world for name, value in zip(names, tensor)}

    def agree(self, stop: bool) -> bool:
        """Rank 0's ``stop``, for every rank."""
        flag = torch.tensor([int(stop)], dtype=torch.int32, device=self.device)
        dist.broadcast(flag, 0)
        return bool(flag.item())
