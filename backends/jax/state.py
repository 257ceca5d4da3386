"""The JAX learner's state as the checkpoint's named arrays, and back (the layout of ``run.ckpt``).

Every leaf of the state pytree is named by its key path (``jax.tree_util.tree_flatten_with_path``),
its parts joined by dots and made framework-neutral by four rules:

- a network layer, a ``(W, b)`` pair in a list of layers, has the parts ``<i>.weight``/``<i>.bias``;
- a position in an optax ``chain`` is named by the kind of its state: ``adam`` for
  ``ScaleByAdamState`` (fields ``count``, ``mu``, ``nu``), ``schedule`` for
  ``ScaleByScheduleState`` (field ``count``), any other ``ScaleByXState`` as ``x`` in snake case;
- the two halves of ``reward_opt`` (and of the paper estimator's ``copies_opt``) are ``networks``
  (latent model, abstraction, posterior) and ``kl_critic``, those of ``obs_stats`` ``mean`` and
  ``std``;
- the parameters keep the names everything outside training reads (:mod:`opeb_cli.skillset`):
  ``theta`` is ``policy.theta``, ``log_side`` is ``skill_side.log_side``, ``nets.<net>...`` is
  ``reward.<net>...``, ``obs_stats.mean``/``.std`` are ``reward.obs_mean``/``.obs_std``, and
  ``replay.*`` stays ``replay.*``. Every other leaf is ``state.<path>``.

So an optimiser's moments mirror the names of the parameters they belong to, e.g.
``state.reward_opt.networks.adam.mu.latent_model.0.weight`` is Adam's first moment of
``reward.latent_model.0.weight``. :mod:`opeb_cli.checkpoint` lists the whole layout.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import DictKey, GetAttrKey, SequenceKey

from opeb_cli.checkpoint import RNG_KEY, CheckpointError

TUPLE_LABELS = {
    "obs_stats": ("mean", "std"),
    "reward_opt": ("networks", "kl_critic"),
    "copies_opt": ("networks", "kl_critic"),  # the paper estimator's persistent copies
}
LAYER_LABELS = ("weight", "bias")
RENAMED = {
    "theta": "policy.theta",
    "log_side": "skill_side.log_side",
    "obs_stats.mean": "reward.obs_mean",
    "obs_stats.std": "reward.obs_std",
}
PREFIXES = {"nets": "reward", "replay": "replay"}


def leaf_names(state: Any) -> list[str]:
    """The checkpoint name of every leaf of ``state``, in ``jax.tree_util.tree_leaves`` order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    names = [_checkpoint_name(state, path) for path, _ in flat]
    if len(set(names)) != len(names):
        repeated = sorted({name for name in names if names.count(name) > 1})
        raise ValueError(f"the learner state has clashing checkpoint names: {repeated}")
    return names


def state_to_arrays(state: Any) -> dict[str, np.ndarray]:
    """The learner state as flat named NumPy arrays."""
    leaves = jax.tree_util.tree_leaves(state)
    return {name: np.asarray(leaf) for name, leaf in zip(leaf_names(state), leaves)}


def arrays_to_state(template: Any, arrays: dict[str, np.ndarray]) -> Any:
    """The state stored in ``arrays``, in the structure (and shapes, dtypes) of ``template``.

    Raises :class:`~opeb_cli.checkpoint.CheckpointError` naming the first array that is missing,
    unexpected or of the wrong shape or dtype.
    """
    leaves, treedef = jax.tree_util.tree_flatten(template)
    names = leaf_names(template)
    missing = [name for name in names if name not in arrays]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise CheckpointError(
            f"the checkpoint lacks the learner-state array {missing[0]!r}{more}: it can be "
            "evaluated but not resumed (written before resuming existed, or by another learner)"
        )
    unexpected = sorted(set(arrays) - set(names) - {RNG_KEY})
    if unexpected:
        raise CheckpointError(
            f"the checkpoint holds {unexpected[0]!r}, which this config's learner does not have"
        )
    restored = []
    for name, leaf in zip(names, leaves):
        value = arrays[name]
        if value.shape != leaf.shape or value.dtype != leaf.dtype:
            raise CheckpointError(
                f"checkpoint array {name!r} is {value.dtype}{list(value.shape)}; the config "
                f"needs {leaf.dtype}{list(leaf.shape)}"
            )
        restored.append(jnp.asarray(value))
    return jax.tree_util.tree_unflatten(treedef, restored)


def make_finite_check(template: Any) -> tuple[list[str], Callable[[Any], jax.Array]]:
    """The names of the floating-point leaves outside the replay buffer, and a jitted check.

    The check maps a state of ``template``'s structure to one boolean per named leaf: true where
    every entry is finite. (Replay entries are checked where they enter: actions and ``s_n``.)
    """
    names = leaf_names(template)
    leaves = jax.tree_util.tree_leaves(template)
    picked = [
        index
        for index, (name, leaf) in enumerate(zip(names, leaves))
        if jnp.issubdtype(leaf.dtype, jnp.floating) and not name.startswith("replay.")
    ]

    @jax.jit
    def all_finite(state: Any) -> jax.Array:
        flat = jax.tree_util.tree_leaves(state)
        return jnp.stack([jnp.all(jnp.isfinite(flat[index])) for index in picked])

    return [names[index] for index in picked], all_finite


def _checkpoint_name(tree: Any, path: tuple) -> str:
    parts: list[str] = []
    parent, node = None, tree
    for key in path:
        if isinstance(key, DictKey):
            child, part = node[key.key], str(key.key)
        elif isinstance(key, GetAttrKey):
            child, part = getattr(node, key.name), key.name
        elif isinstance(key, SequenceKey):
            child = node[key.idx]
            part = _sequence_part(parent, node, key.idx, child, ".".join(parts))
        else:
            raise TypeError(f"unsupported key {key!r} in the learner state")
        parts.append(part)
        parent, node = node, child
    name = ".".join(parts)
    if name in RENAMED:
        return RENAMED[name]
    if parts[0] in PREFIXES:
        return ".".join([PREFIXES[parts[0]], *parts[1:]])
    return f"state.{name}"


def _sequence_part(parent: Any, node: Any, index: int, child: Any, where: str) -> str:
    kind = type(child).__name__
    if type(child).__module__.startswith("optax") and kind.endswith("State"):
        stem = kind.removesuffix("State").removeprefix("ScaleBy") or kind
        return re.sub(r"(?<!^)(?=[A-Z])", "_", stem).lower()
    labels = TUPLE_LABELS.get(where)
    if labels is not None and len(labels) == len(node):
        return labels[index]
    if isinstance(node, tuple) and len(node) == 2 and isinstance(parent, list):
        return LAYER_LABELS[index]
    return str(index)
