"""A tiny third-party package that plugs environments into opeb (used by the tests only).

Its ``*.dist-info/entry_points.txt`` declares them in the group ``opeb.environments``; a test puts
this folder on ``sys.path`` so ``importlib.metadata`` finds it, as it would an installed package.

- ``toy-line``: a point on a line moved by ``n`` steps ``u + 0.01 xi``, ``u`` clipped to
  ``[-0.5, 0.5]``; ``s_n`` is its position (a pure array-API function of the action and noise).
- ``toy-broken``: deliberately broken variants of it, ``kind`` = ``random`` (draws randomness of
  its own), ``nan`` (NaN beyond the bounds) or ``shape`` (``s_n`` twice as wide as declared).
- ``LINE``: the default ``toy-line`` as an object rather than a factory.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace

from environments import Environment, NoiseSpec

BOUND = 0.5


def _rollout(n: int):
    def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
        xp = array_namespace(a)
        u = xp.clip(a, -BOUND, BOUND)
        position = xp.cumsum(u + 0.01 * xp.astype(noise["xi"], u.dtype), axis=1)
        return position[:, :, None], position[:, :, None]

    return rollout


def make_line(n: int = 3, skill_dim: int = 1) -> Environment:
    """The toy line with ``n`` steps per skill and a ``skill_dim``-d skill cube."""
    return Environment(
        name=f"toy-line-{n}",
        description=f"A point on a line, {n} steps",
        n_steps=n,
        primitive_low=(-BOUND,),
        primitive_high=(BOUND,),
        obs_dim=1,
        skill_dim=skill_dim,
        truth_dim=1,
        s0=(0.0,),
        truth_s0=(0.0,),
        noise={"xi": NoiseSpec(shape=(n,), kind="normal")},
        rollout=_rollout(n),
    )


def make_broken(kind: str = "random") -> Environment:
    """A broken toy line: see the module docstring for the kinds."""
    good = make_line()

    def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
        observations, truths = good.rollout(a, noise)
        if kind == "random":
            observations = observations + np.random.default_rng().normal(size=observations.shape)
        elif kind == "nan":
            observations = np.where(np.abs(np.asarray(a))[:, :, None] > 1, np.nan, observations)
        elif kind == "shape":
            observations = np.concatenate([observations, observations], axis=2)
        return observations, truths

    return Environment(**{**good.__dict__, "name": f"toy-broken-{kind}", "rollout": rollout})


LINE = make_line()
