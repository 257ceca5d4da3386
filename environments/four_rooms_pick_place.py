"""Stochastic Four Rooms Pick-and-Place (``four-rooms-pick-place``), as ``environments.md`` says.

The ``four-rooms`` arena, walls, noise and relocation, with an object: the state is the agent's
offset ``o_a`` and the object's offset ``o_b`` from the centre of their room. At every primitive
step the agent moves exactly as in ``four-rooms``; with the gripper closed (``grip > 0``) and the
object within ``r = 0.15`` of the agent before the move, the object moves with the agent (see
:mod:`environments.carry`); then both are relocated, offsets kept, to the **same** room drawn
afresh. Start ``o_a = (0, 0)``, ``o_b = (0.1, 0)`` in room 0. The observation is
``(c_k + o_a, c_k + o_b)``; the ground truth is ``(o_a, o_b)``; the skill cube is 4-dimensional.

Choices where the spec is silent: as in ``four-rooms``, the room of step ``t`` is
``noise["room"][:, t]``; the grip is clipped to ``[-1, 1]`` with the other bounds, which does not
change its sign.
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace

from environments.base import Environment, NoiseSpec
from environments.carry import pick_and_place_path
from environments.four_rooms import NOISE_SCALE, ROOM_CENTRES, STEP_BOUND, WALL

N_STEPS = 5
REACH = 0.15
AGENT_START = (0.0, 0.0)
OBJECT_START = (0.1, 0.0)
LOW = (-STEP_BOUND, -STEP_BOUND, -1.0)
HIGH = (STEP_BOUND, STEP_BOUND, 1.0)


def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
    """Observations ``[batch, 5, 4]`` and offsets ``(o_a, o_b)`` ``[batch, 5, 4]`` per step."""
    xp = array_namespace(a)
    path = pick_and_place_path(
        a, noise["xi"], low=LOW, high=HIGH, agent_start=AGENT_START, object_start=OBJECT_START,
        noise_scale=NOISE_SCALE, bound=WALL, reach=REACH,
    )
    centres = xp.asarray(ROOM_CENTRES, dtype=path[0][0].dtype)
    observations, truths = [], []
    for t, (agent, obj) in enumerate(path):
        room = xp.take(centres, xp.astype(noise["room"][:, t], xp.int32), axis=0)
        observations.append(xp.concat([room + agent, room + obj], axis=-1))
        truths.append(xp.concat([agent, obj], axis=-1))
    return xp.stack(observations, axis=1), xp.stack(truths, axis=1)


FOUR_ROOMS_PICK_PLACE = Environment(
    name="four-rooms-pick-place",
    description="Stochastic Four Rooms Pick-and-Place: agent and object relocated together",
    n_steps=N_STEPS,
    primitive_low=LOW,
    primitive_high=HIGH,
    obs_dim=4,
    skill_dim=4,
    truth_dim=4,
    s0=(
        ROOM_CENTRES[0][0] + AGENT_START[0],
        ROOM_CENTRES[0][1] + AGENT_START[1],
        ROOM_CENTRES[0][0] + OBJECT_START[0],
        ROOM_CENTRES[0][1] + OBJECT_START[1],
    ),
    truth_s0=(*AGENT_START, *OBJECT_START),
    noise={
        "xi": NoiseSpec(shape=(N_STEPS, 2), kind="normal"),
        "room": NoiseSpec(shape=(N_STEPS,), kind="integers", high=4),
    },
    rollout=rollout,
    truth_half_width=WALL,
    truth_parts=("agent", "object"),
    truth_labels=("agent x offset", "agent y offset", "object x offset", "object y offset"),
)
