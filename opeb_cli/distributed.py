"""Several processes training one run: who they are, how they meet, and which of them writes.

A run can span processes (one per GPU, or several hosts). Each process runs ``opeb train`` with
the same arguments; they meet at a coordinator and split the parameter-specific copies between
them (the backends do the splitting). Process 0 alone writes the run folder: ``config.yaml``,
``metrics.jsonl`` and the checkpoints.

Where the processes come from:

- **JAX**: ``--coordinator HOST:PORT --num-processes N --process-id I``, each falling back on
  the environment variables ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and
  ``JAX_PROCESS_ID``; then ``jax.distributed.initialize``.
- **torch**: the same flags, falling back on what ``torchrun`` sets (``MASTER_ADDR`` and
  ``MASTER_PORT``, ``WORLD_SIZE``, ``RANK``); then ``torch.distributed.init_process_group``:
  NCCL when the learner's device is a GPU (each rank takes ``cuda:LOCAL_RANK``, see
  :func:`backends.torch.runtime.training_device`), gloo when it is the CPU.

With neither flags nor variables there is one process and nothing is started.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

VARIABLES = {
    "jax": ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"),
    "torch": ("MASTER_ADDR:MASTER_PORT", "WORLD_SIZE", "RANK"),
}


class DistributedSetupError(ValueError):
    """The processes' settings do not fit together (a user error)."""


@dataclass(frozen=True)
class Processes:
    """This process's place in a run: ``index`` of ``count``, meeting at ``coordinator``."""

    count: int = 1
    index: int = 0
    coordinator: str | None = None

    @property
    def main(self) -> bool:
        """Whether this process writes the run folder (process 0)."""
        return self.index == 0


def _integer(text: str | None, what: str) -> int | None:
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise DistributedSetupError(f"{what} must be a whole number, got {text!r}") from None


def _coordinator_from(backend: str, environ: Mapping[str, str]) -> str | None:
    if backend == "torch":
        host, port = environ.get("MASTER_ADDR"), environ.get("MASTER_PORT")
        return f"{host}:{port}" if host and port else None
    return environ.get("JAX_COORDINATOR_ADDRESS") or None


def resolve(
    backend: str,
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> Processes:
    """This process's place from the flags, else from the backend's usual variables."""
    environ = os.environ if environ is None else environ
    _, count_name, index_name = VARIABLES.get(backend, VARIABLES["jax"])
    if num_processes is None:
        num_processes = _integer(environ.get(count_name), count_name)
    if process_id is None:
        process_id = _integer(environ.get(index_name), index_name)
    coordinator = coordinator or _coordinator_from(backend, environ)
    count = 1 if num_processes is None else num_processes
    index = 0 if process_id is None else process_id
    if count < 1:
        raise DistributedSetupError(f"--num-processes must be at least 1, got {count}")
    if not 0 <= index < count:
        raise DistributedSetupError(
            f"--process-id must be in 0..{count - 1} for {count} processes, got {index}"
        )
    if count > 1 and not coordinator:
        raise DistributedSetupError(
            f"{count} processes need --coordinator HOST:PORT (the address of process 0)"
        )
    if coordinator and (":" not in coordinator or not coordinator.rsplit(":", 1)[1].isdigit()):
        raise DistributedSetupError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
    return Processes(count, index, coordinator if count > 1 else None)


def start(backend: str, processes: Processes) -> None:
    """Join the other processes (nothing to do for one process)."""
    if processes.count == 1:
        return
    if backend == "torch":
        import torch
        import torch.distributed as dist

        from backends.torch.runtime import training_device

        if not dist.is_initialized():
            device = training_device()
            if device.type == "cuda":
                torch.cuda.set_device(device)
            dist.init_process_group(
                "nccl" if device.type == "cuda" else "gloo",
                init_method=f"tcp://{processes.coordinator}",
                world_size=processes.count,
                rank=processes.index,
            )
        return
    import jax

    jax.distributed.initialize(processes.coordinator, processes.count, processes.index)
