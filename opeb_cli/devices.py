"""``opeb devices``: a backend's devices, its mesh or world size, and how a preset's copies split.

JAX spreads the per-parameter copies over every device it sees with a one-axis mesh
(:mod:`backends.jax.sharding`); torch gives each ``torchrun`` rank a block of them
(:mod:`backends.torch.distributed`). Both split them the same way
(:func:`backends.protocol.copy_blocks`). The pathwise estimator has no copies axis: every device
or rank would compute the same update, so it trains on one device per process and more devices
do not make it faster.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import environments
from backends.core import count_parameters
from backends.protocol import copy_blocks, padded_copies
from opeb_cli.config import Config, policy_sizes_of


@dataclass(frozen=True)
class DeviceReport:
    """What one backend sees in this process."""

    backend: str
    version: str
    devices: list[str]
    parts: int
    parts_name: str
    notes: list[str]


def jax_report() -> DeviceReport:
    """JAX's devices; the mesh is one axis over all of them."""
    import jax

    devices = jax.devices()
    names = [f"{device.platform}:{device.id}" for device in devices]
    notes = []
    if jax.process_count() == 1:
        notes.append(
            "several hosts: run opeb train on each with --coordinator HOST:PORT "
            "--num-processes N --process-id I (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
            "JAX_PROCESS_ID); the mesh then spans every process's devices"
        )
    if devices[0].platform == "cpu" and len(devices) == 1:
        notes.append("JAX_NUM_CPU_DEVICES=N (set before JAX starts) simulates N CPU devices")
    return DeviceReport("jax", jax.__version__, names, len(devices), "mesh axis 'copies'", notes)


def torch_report() -> DeviceReport:
    """torch's ranks: ``WORLD_SIZE`` (set by ``torchrun``), each on its learner's device."""
    import torch

    from backends.torch.runtime import DEVICE_VARIABLE, training_device

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    device = training_device()
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if device.type == "cuda":
        group = "NCCL"
        devices = [f"cuda:{rank % gpus} (rank {rank})" for rank in range(world)]
        where = (
            f"the torch learner's tensors are on the GPU (cuda:LOCAL_RANK; {gpus} visible); "
            f"{DEVICE_VARIABLE}=cpu keeps them on the CPU"
        )
    else:
        group = "gloo"
        devices = [f"cpu (rank {rank})" for rank in range(world)]
        where = (
            "the torch learner's tensors are on the CPU, one thread per rank (OPEB_TORCH_THREADS)"
        )
        if gpus:
            where += f"; {gpus} CUDA device(s) visible, not used ({DEVICE_VARIABLE})"
    notes = [
        f"torchrun --nproc_per_node=N opeb train ... starts N ranks on this host ({group}); "
        "add --nnodes, --node_rank and --rdzv_endpoint for several hosts",
        where,
    ]
    return DeviceReport("torch", torch.__version__, devices, world, "world size (ranks)", notes)


def copies_of(config: Config) -> int | None:
    """The parameter-specific copies of ``config`` (``|theta| + 1`` for per-parameter, ``|theta|``
    for paper), ``None`` for pathwise."""
    if config.estimator not in ("per-parameter", "paper"):
        return None
    env = environments.get_environment(config.env)
    n_theta = count_parameters(policy_sizes_of(config, env))
    return n_theta + 1 if config.estimator == "per-parameter" else n_theta


def split_lines(config: Config, preset: str, parts: int, part_name: str) -> list[str]:
    """How ``config``'s copies would be split over ``parts`` devices or ranks, in words."""
    copies = copies_of(config)
    if copies is None:
        return [
            f"preset {preset}: the pathwise estimator has no copies axis; each process computes "
            "the whole update on its first device (process 0 writes the run), so more devices "
            "do not make it faster",
        ]
    if config.estimator == "paper" and part_name == "rank":
        return [
            f"preset {preset}: {copies:,} copies (one per policy parameter); torch's paper "
            "estimator does not split them: every rank computes all of them (the same numbers on "
            "each), so more ranks do not make it faster (JAX shards them over devices)",
        ]
    padded = padded_copies(copies, parts)
    what = (
        "one per policy parameter"
        if config.estimator == "paper"
        else f"{copies - 1:,} policy parameters + the skill side"
    )
    lines = [
        f"preset {preset}: {copies:,} copies ({what}) over {parts} "
        f"{part_name}{'s' if parts != 1 else ''}"
    ]
    if padded != copies:
        lines.append(
            f"padded to {padded:,} ({padded - copies} padding "
            f"cop{'y' if padded - copies == 1 else 'ies'}, whose results are dropped)"
        )
    for index, (start, stop) in enumerate(copy_blocks(copies, parts)):
        pad = padded // parts - (stop - start)
        extra = f" + {pad} padding" if pad else ""
        span = f"copies {start}-{stop - 1}" if stop > start else "no copies"
        lines.append(f"  {part_name} {index}: {span} ({stop - start}{extra})")
    return lines


def report_lines(config: Config, preset: str) -> list[str]:
    """The lines ``opeb devices`` prints for ``config``'s backend and preset."""
    jax_backend = config.backend == "jax"
    report = jax_report() if jax_backend else torch_report()
    return [
        f"backend: {report.backend} {report.version}",
        f"devices: {len(report.devices)}: {', '.join(report.devices)}",
        f"{report.parts_name}: {report.parts}",
        *split_lines(config, preset, report.parts, "device" if jax_backend else "rank"),
        *(f"note: {note}" for note in report.notes),
    ]
