"""RGB QR Code Pick-and-Place (``qr-pick-place``), exactly as ``environments.md`` specifies.

``qr-nav`` with an object at ``q`` (start ``(0.2, 0)``) that the agent carries with the
pick-and-place rule of :mod:`environments.carry` (reach radius 0.3, clipped to ``[-1, 1]^2``).
Primitive action ``(dx, dy, grip)`` in ``[-0.4, 0.4]^2 x [-1, 1]``. The image draws the object
first, in black (``bg (1 - v)``), then the agent in white on top; the ground truth is ``(p, q)``
and the skill cube is 4-dimensional.

Choice where the spec is silent: ``s0`` is the start scene on the expected background (0.4).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace

from environments import qr_code
from environments.base import Environment, NoiseSpec
from environments.carry import pick_and_place_path
from environments.qr_nav import ARENA, NOISE_SCALE, STEP_BOUND

N_STEPS = 5
REACH = 0.3
AGENT_START = (0.0, 0.0)
OBJECT_START = (0.2, 0.0)
LOW = (-STEP_BOUND, -STEP_BOUND, -1.0)
HIGH = (STEP_BOUND, STEP_BOUND, 1.0)


def render(bg: Any, agent: Any, obj: Any) -> Any:
    """The flattened scene: the object in black, then the agent in white, over ``bg``."""
    return qr_code.flatten(qr_code.draw_agent(qr_code.draw_object(bg, obj), agent))


def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
    """Images ``[batch, 5, 507]`` and ``(p, q)`` ``[batch, 5, 4]`` after each primitive step."""
    xp = array_namespace(a)
    path = pick_and_place_path(
        a, noise["xi"], low=LOW, high=HIGH, agent_start=AGENT_START, object_start=OBJECT_START,
        noise_scale=NOISE_SCALE, bound=ARENA, reach=REACH,
    )
    bg = qr_code.background(noise, path[0][0].dtype)
    images = [render(bg, agent, obj) for agent, obj in path]
    truths = [xp.concat([agent, obj], axis=-1) for agent, obj in path]
    return xp.stack(images, axis=1), xp.stack(truths, axis=1)


def start_image() -> tuple[float, ...]:
    """``s0``: the start scene on the expected background."""
    bg = qr_code.mean_background(1, np, np.float32)
    agent = np.asarray([AGENT_START], np.float32)
    image = render(bg, agent, np.asarray([OBJECT_START], np.float32))
    return tuple(float(x) for x in image[0])


QR_PICK_PLACE = Environment(
    name="qr-pick-place",
    description="RGB QR Code Pick-and-Place: a white agent carries a black object on a QR code",
    n_steps=N_STEPS,
    primitive_low=LOW,
    primitive_high=HIGH,
    obs_dim=qr_code.OBS_DIM,
    skill_dim=4,
    truth_dim=4,
    s0=start_image(),
    truth_s0=(*AGENT_START, *OBJECT_START),
    noise={"xi": NoiseSpec(shape=(N_STEPS, 2), kind="normal"), **qr_code.BACKGROUND_NOISE},
    rollout=rollout,
    truth_half_width=ARENA,
    truth_parts=("agent", "object"),
    truth_labels=("agent x", "agent y", "object x", "object y"),
    image_shape=qr_code.IMAGE_SHAPE,
)
