"""The pick-and-place carry rule shared by ``four-rooms-pick-place`` and ``qr-pick-place``.

If the gripper is closed (``grip > 0``) and the object lies within the reach radius of the agent
*before* the agent moves (Euclidean distance ``<= r``), the object moves by the agent's actual
displacement (noise and wall clipping included) and is then clipped to the arena; otherwise it
stays where it is. :func:`pick_and_place_path` runs the whole primitive-step loop that both tasks
share (clip the actions, move the agent with its noise inside the walls, carry); each task only
turns the positions into its observation.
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


def pick_and_place_path(
    a: Any,
    xi: Any,
    *,
    low: tuple[float, ...],
    high: tuple[float, ...],
    agent_start: tuple[float, float],
    object_start: tuple[float, float],
    noise_scale: float,
    bound: float,
    reach: float,
) -> list[tuple[Any, Any]]:
    """Agent and object positions ``([batch, 2], [batch, 2])`` after each primitive step.

    ``a`` ``[batch, n * 3]`` holds the primitive actions ``(dx, dy, grip)``, clipped to
    ``[low, high]``; ``xi`` ``[batch, n, 2]`` is the standard normal step noise, scaled by
    ``noise_scale``. Agent and object stay within ``[-bound, bound]^2``.
    """
    xp = array_namespace(a)
    batch, n_steps = a.shape[0], xi.shape[1]
    u = xp.reshape(a, (batch, n_steps, 3))
    u = xp.clip(u, xp.asarray(low, dtype=u.dtype), xp.asarray(high, dtype=u.dtype))
    xi = xp.astype(xi, u.dtype)
    agent = xp.zeros((batch, 2), dtype=u.dtype) + xp.asarray(agent_start, dtype=u.dtype)
    obj = xp.zeros((batch, 2), dtype=u.dtype) + xp.asarray(object_start, dtype=u.dtype)
    path = []
    for t in range(n_steps):
        agent_next = xp.clip(agent + u[:, t, :2] + noise_scale * xi[:, t, :], -bound, bound)
        obj = carried(agent, agent_next, obj, u[:, t, 2], reach, -bound, bound)
        agent = agent_next
        path.append((agent, obj))
    return path
