"""The torch learner's ``state.*`` arrays: what ``opeb train --resume`` needs beyond the skillset.

The names, shapes and dtypes are the JAX backend's (:mod:`backends.jax.state`, listed in
:mod:`opeb_cli.checkpoint`), so a run continues under either backend from the same arrays:

- an optimiser ``<opt>`` is ``state.<opt>.adam.count`` (int32), ``state.<opt>.adam.mu<name>``
  and ``.nu<name>`` (each moment named after its parameter, e.g. ``.latent_model.0.weight``) and,
  where the step size decays, ``state.<opt>.schedule.count``; SGD has only the schedule's count.
  The functional optimisers of :mod:`backends.torch.optim` keep one count for both, as optax's
  two counts of one chain stay equal;
- ``state.kappa``: the per-parameter inner critics;
- ``state.rng_key``: torch's generator state (uint8). A JAX run's key (uint32 ``[2]``) cannot
  continue in torch's generator, so a JAX run resumed under torch reseeds the generator from
  that key: deterministic, but not the random stream JAX would have drawn.
"""

from __future__ import annotations

import numpy as np
import torch

from backends.torch import networks, optim
from backends.torch.networks import from_numpy, to_numpy
from opeb_cli.checkpoint import RNG_KEY, CheckpointError


def layer_names(depth: int) -> list[str]:
    """``.0.weight``, ``.0.bias``, ``.1.weight`` ...: the parameters of ``depth`` layers."""
    return [f".{index}.{part}" for index in range(depth) for part in ("weight", "bias")]


def parameter_names(nets: dict[str, networks.Layers], names: tuple[str, ...]) -> list[str]:
    """The moment-name suffixes of ``networks.flatten(nets, names)``, in its order."""
    return [f".{name}{layer}" for name in names for layer in layer_names(len(nets[name]))]


def optimiser_to_arrays(
    prefix: str, state: optim.AdamState, rule: str, names: list[str], schedule: bool
) -> dict[str, np.ndarray]:
    """One optimiser's state under ``state.<prefix>``."""
    count, mu, nu = state
    steps = np.asarray(int(round(float(count))), np.int32)
    arrays = {}
    if rule == "adam":
        arrays[f"state.{prefix}.adam.count"] = steps
        for name, first, second in zip(names, mu, nu):
            arrays[f"state.{prefix}.adam.mu{name}"] = to_numpy(first)
            arrays[f"state.{prefix}.adam.nu{name}"] = to_numpy(second)
    if schedule:
        arrays[f"state.{prefix}.schedule.count"] = steps
    return arrays


def optimiser_from_arrays(
    arrays: dict[str, np.ndarray],
    prefix: str,
    rule: str,
    names: list[str],
    schedule: bool,
    device: torch.device | str = "cpu",
) -> optim.AdamState:
    """The inverse of :func:`optimiser_to_arrays`, its tensors on ``device``."""
    kind = "adam" if rule == "adam" else "schedule"
    count_name = f"state.{prefix}.{kind}.count"
    count = torch.tensor(float(_get(arrays, count_name)), device=device)
    if rule != "adam":
        return count, [], []
    mu = [from_numpy(_get(arrays, f"state.{prefix}.adam.mu{name}"), device) for name in names]
    nu = [from_numpy(_get(arrays, f"state.{prefix}.adam.nu{name}"), device) for name in names]
    return count, mu, nu


def generator_to_array(generator: torch.Generator) -> np.ndarray:
    """The generator's state as the checkpoint's ``state.rng_key``."""
    return generator.get_state().numpy().copy()


def restore_generator(generator: torch.Generator, key: np.ndarray | None) -> str | None:
    """Continue ``generator`` from a checkpoint's ``state.rng_key``; say so when it reseeds."""
    if key is None:
        raise CheckpointError(
            f"the checkpoint lacks {RNG_KEY!r}, the random state: it can be evaluated but not "
            "resumed"
        )
    if key.dtype == np.uint8 and key.shape == tuple(generator.get_state().shape):
        generator.set_state(torch.from_numpy(np.ascontiguousarray(key)))
        return None
    if key.dtype == np.uint32 and key.shape == (2,):
        generator.manual_seed((int(key[0]) << 32) | int(key[1]))
        return "a JAX random key: torch's generator is reseeded from it"
    raise CheckpointError(
        f"checkpoint array {RNG_KEY!r} is {key.dtype}{list(key.shape)}: neither torch's "
        "generator state nor a JAX key"
    )


def check_layout(arrays: dict[str, np.ndarray], template: dict[str, np.ndarray]) -> None:
    """Refuse arrays that lack a name of ``template``, add one, or differ in shape or dtype."""
    missing = [name for name in template if name not in arrays]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise CheckpointError(
            f"the checkpoint lacks the learner-state array {missing[0]!r}{more}: it can be "
            "evaluated but not resumed (written before resuming existed, or by another learner)"
        )
    unexpected = sorted(set(arrays) - set(template) - {RNG_KEY})
    if unexpected:
        raise CheckpointError(
            f"the checkpoint holds {unexpected[0]!r}, which this config's learner does not have"
        )
    for name, expected in template.items():
        if name == RNG_KEY:
            continue
        value = arrays[name]
        if value.shape != expected.shape or value.dtype != expected.dtype:
            raise CheckpointError(
                f"checkpoint array {name!r} is {value.dtype}{list(value.shape)}; the config "
                f"needs {expected.dtype}{list(expected.shape)}"
            )


def _get(arrays: dict[str, np.ndarray], name: str) -> np.ndarray:
    try:
        return arrays[name]
    except KeyError:
        raise CheckpointError(f"the checkpoint lacks the learner-state array {name!r}") from None

