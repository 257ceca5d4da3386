"""The pick-and-place carry rule shared by ``four-rooms-pick-place`` and ``qr-pick-place``.

If the gripper is closed (``grip > 0``) and the object lies within the reach radius of the agent
*before* the agent moves (Euclidean distance ``<= r``), the object moves by the agent's actual
displacement (noise and wall clipping included) and is then clipped to the arena; otherwise it
stays where it is.
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace


def carried(
    agent: Any, agent_next: Any, obj: Any, grip: Any, reach: float, low: float, high: float
) -> Any:
    """The object's next position ``[batch, 2]`` under the carry rule."""
    xp = array_namespace(agent)
    distance = xp.sqrt(xp.sum((agent - obj) ** 2, axis=-1))
    holds = (grip > 0) & (distance <= reach)
    moved = xp.clip(obj + (agent_next - agent), low, high)
    return xp.where(holds[:, None], moved, obj)
