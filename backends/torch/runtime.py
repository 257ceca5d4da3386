"""How the torch backend runs on this machine: its device, CPU threads, ``torch.compile``.

``OPEB_TORCH_DEVICE`` names the device the learner's tensors live on (``cpu``, ``cuda``,
``cuda:1``). Unset, it is the GPU of this process when torch sees one (``cuda:LOCAL_RANK`` under
``torchrun``, so each rank of a host takes its own GPU) and the CPU otherwise. Random draws are
always made on the CPU with the run's ``torch.Generator`` and then moved, so a run draws the same
numbers on any device and its checkpoint's generator state resumes anywhere.

``OPEB_TORCH_THREADS`` sets torch's intra-op threads (default 1). Measured on the project's
2-core machine: the update's matmuls are small (batch 64 to 256, 64 wide), so a second thread
buys little when it is free and costs 7x to 140x when another process holds the other core,
because every parallel op then waits for it (``docs/algorithm.md``, "What the
parameter-specific copies cost").

``OPEB_TORCH_COMPILE`` (default 1) compiles each training step whole with ``torch.compile``
(inductor, C++ kernels): forward, ``torch.func`` gradient and optimiser in one graph, as ``jax.jit``
does. The first call of each step compiles it (tens of seconds, cached on disk by inductor);
``0`` runs the same functions eagerly (the tests do, to skip the compile). When compiling fails
(no C++ compiler, say), the step warns once and runs eagerly.
"""

from __future__ import annotations

import inspect
import os
import warnings
from collections.abc import Callable
from typing import Any

import torch

from backends import BackendUnavailableError

DEVICE_VARIABLE = "OPEB_TORCH_DEVICE"
THREADS_VARIABLE = "OPEB_TORCH_THREADS"
COMPILE_VARIABLE = "OPEB_TORCH_COMPILE"
DEFAULT_THREADS = 1


def configure_threads() -> int:
    """Set torch's intra-op (and, once per process, inter-op) threads; return the count."""
    threads = int(os.environ.get(THREADS_VARIABLE, DEFAULT_THREADS))
    if threads < 1:
        raise ValueError(f"{THREADS_VARIABLE} must be at least 1, got {threads}")
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set, or inter-op work has started: it can be set once per process
    return threads


class DeviceError(BackendUnavailableError):
    """``OPEB_TORCH_DEVICE`` names a device this machine does not have."""


def training_device(environ: dict[str, str] | None = None) -> torch.device:
    """The device of this process's learner (``OPEB_TORCH_DEVICE``, else its GPU, else CPU)."""
    environ = os.environ if environ is None else environ
    local_rank = int(environ.get("LOCAL_RANK", "0") or 0)
    name = environ.get(DEVICE_VARIABLE, "").strip()
    if not name:
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % torch.cuda.device_count())
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise DeviceError(f"{DEVICE_VARIABLE}={name!r} is not a torch device ({error})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{DEVICE_VARIABLE}={name!r}, but torch sees no CUDA device")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
        elif device.index >= torch.cuda.device_count():
            raise DeviceError(
                f"{DEVICE_VARIABLE}={name!r}, but torch sees {torch.cuda.device_count()} CUDA "
                "device(s)"
            )
    elif device.type != "cpu":
        raise DeviceError(f"{DEVICE_VARIABLE}={name!r}: the torch backend runs on cpu or cuda")
    return device


def describe_devices(processes: int = 1, device: torch.device | None = None) -> str:
    """The devices torch trains on, for the record: e.g. ``1 x cpu (1 thread)``,
    ``2 x cpu (2 processes, 1 thread each)`` over ``torchrun`` ranks, or
    ``1 x cuda (NVIDIA H100 80GB HBM3)``."""
    if device is not None and device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        if processes == 1:
            return f"1 x cuda ({name})"
        return f"{processes} x cuda ({processes} processes, {name})"
    threads = torch.get_num_threads()
    plural = "s" if threads != 1 else ""
    if processes == 1:
        return f"1 x cpu ({threads} thread{plural})"
    return f"{processes} x cpu ({processes} processes, {threads} thread{plural} each)"


def compile_enabled() -> bool:
    """Whether steps are compiled (``OPEB_TORCH_COMPILE``, default on)."""
    return os.environ.get(COMPILE_VARIABLE, "1").strip().lower() not in ("0", "false", "no", "")


def compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled with ``torch.compile`` when enabled; eager if compiling fails."""
    if not compile_enabled():
        return fn
    # Each step class is compiled once per configuration (its fields are guarded); a process
    # that builds many learners (tests, benchmarks) would otherwise hit dynamo's default limit
    # of 8 graphs per function and silently run that step eagerly.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    # A callable object compiles through its bound ``__call__``: each step class then has its
    # own code object, hence its own cache of compiled graphs (guarded on the object's fields).
    target = fn if inspect.isfunction(fn) else fn.__call__
    # cpp_wrapper: the generated code calls its kernels from C++, not Python (measured: 6% off
    # the default four-rooms update, whose steps are small).
    compiled_fn = torch.compile(target, dynamic=False, options={"cpp_wrapper": True})
    current = [compiled_fn]

    def call(*args: Any, **kwargs: Any) -> Any:
        if current[0] is fn:
            return fn(*args, **kwargs)
        try:
            return compiled_fn(*args, **kwargs)
        except Exception as error:  # noqa: BLE001 (any compiler failure falls back to eager)
            warnings.warn(
                f"torch.compile failed ({type(error).__name__}: {str(error)[:200]}); "
                f"running eagerly",
                RuntimeWarning,
                stacklevel=2,
            )
            current[0] = fn
            return fn(*args, **kwargs)

    return call
