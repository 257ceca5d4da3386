"""Stochastic Four Rooms Navigation (``four-rooms``), exactly as ``environments.md`` specifies.

A point agent keeps an offset ``o`` from the centre of its room, inside the walls
``[-0.4, 0.4]^2``. Each of the 5 primitive steps moves it by ``u + 0.003 * xi`` (``u`` clipped to
``[-0.2, 0.2]^2``, ``xi`` standard normal), clips it to the walls, and then relocates it, offset
kept, to a room drawn uniformly afresh. The observation is the room centre plus the offset; the
ground truth is the offset, which is the abstract state a skill can target.

Choice where the spec is silent: the room drawn at step ``t`` is ``noise["room"][:, t]``; only
the last one is visible in ``s_n``, but :func:`rollout` returns every step's observation.
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace

from environments.base import Environment, NoiseSpec

ROOM_CENTRES = ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5))
WALL = 0.4
STEP_BOUND = 0.2
NOISE_SCALE = 0.003
N_STEPS = 5


def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
    """Observations ``[batch, 5, 2]`` and offsets ``[batch, 5, 2]`` after each primitive step."""
    xp = array_namespace(a)
    batch = a.shape[0]
    u = xp.clip(xp.reshape(a, (batch, N_STEPS, 2)), -STEP_BOUND, STEP_BOUND)
    xi = xp.astype(noise["xi"], u.dtype)
    centres = xp.asarray(ROOM_CENTRES, dtype=u.dtype)
    offset = xp.zeros((batch, 2), dtype=u.dtype)
    observations, offsets = [], []
    for t in range(N_STEPS):
        offset = xp.clip(offset + u[:, t, :] + NOISE_SCALE * xi[:, t, :], -WALL, WALL)
        room = xp.take(centres, xp.astype(noise["room"][:, t], xp.int32), axis=0)
        observations.append(room + offset)
        offsets.append(offset)
    return xp.stack(observations, axis=1), xp.stack(offsets, axis=1)


FOUR_ROOMS = Environment(
    name="four-rooms",
    description="Stochastic Four Rooms Navigation: a point relocated to a random room every step",
    n_steps=N_STEPS,
    primitive_low=(-STEP_BOUND, -STEP_BOUND),
    primitive_high=(STEP_BOUND, STEP_BOUND),
    obs_dim=2,
    skill_dim=2,
    truth_dim=2,
    s0=ROOM_CENTRES[0],
    truth_s0=(0.0, 0.0),
    noise={
        "xi": NoiseSpec(shape=(N_STEPS, 2), kind="normal"),
        "room": NoiseSpec(shape=(N_STEPS,), kind="integers", high=4),
    },
    rollout=rollout,
    truth_half_width=WALL,
    truth_parts=("agent",),
    truth_labels=("x offset", "y offset"),
)
