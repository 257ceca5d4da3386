"""RGB QR Code Navigation (``qr-nav``), exactly as ``environments.md`` specifies.

A point agent at ``p`` in the open square ``[-1, 1]^2`` (clipped at the border), starting at the
origin, moves by ``u + 0.003 xi`` per primitive step with ``u`` in ``[-0.4, 0.4]^2``. After the
fifth step it is observed as a white bilinear sprite on a 13 x 13 RGB QR-code background drawn
afresh for the skill (:mod:`environments.qr_code`): ``s_n`` has 507 values in [0, 1] whose
background carries no information about the skill. The ground truth is ``p``.

Choice where the spec is silent: the start observation ``s0``, which the policy reads, cannot be
random, so it is the agent at the origin drawn on the expected background (every value 0.4).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace

from environments import qr_code
from environments.base import Environment, NoiseSpec

N_STEPS = 5
STEP_BOUND = 0.4
NOISE_SCALE = 0.003
ARENA = 1.0
START = (0.0, 0.0)


def rollout(a: Any, noise: dict[str, Any]) -> tuple[Any, Any]:
    """Images ``[batch, 5, 507]`` and positions ``[batch, 5, 2]`` after each primitive step."""
    xp = array_namespace(a)
    batch = a.shape[0]
    u = xp.clip(xp.reshape(a, (batch, N_STEPS, 2)), -STEP_BOUND, STEP_BOUND)
    xi = xp.astype(noise["xi"], u.dtype)
    bg = qr_code.background(noise, u.dtype)
    position = xp.zeros((batch, 2), dtype=u.dtype) + xp.asarray(START, dtype=u.dtype)
    images, positions = [], []
    for t in range(N_STEPS):
        position = xp.clip(position + u[:, t, :] + NOISE_SCALE * xi[:, t, :], -ARENA, ARENA)
        images.append(qr_code.flatten(qr_code.draw_agent(bg, position)))
        positions.append(position)
    return xp.stack(images, axis=1), xp.stack(positions, axis=1)


def start_image() -> tuple[float, ...]:
    """``s0``: the agent at the origin on the expected background."""
    image = qr_code.draw_agent(
        qr_code.mean_background(1, np, np.float32), np.asarray([START], np.float32)
    )
    return tuple(float(x) for x in qr_code.flatten(image)[0])


QR_NAV = Environment(
    name="qr-nav",
    description="RGB QR Code Navigation: a white dot on a 13x13 background redrawn every step",
    n_steps=N_STEPS,
    primitive_low=(-STEP_BOUND, -STEP_BOUND),
    primitive_high=(STEP_BOUND, STEP_BOUND),
    obs_dim=qr_code.OBS_DIM,
    skill_dim=2,
    truth_dim=2,
    s0=start_image(),
    truth_s0=START,
    noise={"xi": NoiseSpec(shape=(N_STEPS, 2), kind="normal"), **qr_code.BACKGROUND_NOISE},
    rollout=rollout,
    truth_half_width=ARENA,
    truth_parts=("agent",),
    truth_labels=("agent x", "agent y"),
    image_shape=qr_code.IMAGE_SHAPE,
)
