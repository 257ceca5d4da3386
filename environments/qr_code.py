"""The RGB QR-code images of ``qr-nav`` and ``qr-pick-place``: background and bilinear sprites.

An image is 13 x 13 RGB, flattened row-major as ``[row, col, channel]`` (507 values in [0, 1]);
row 0 is ``y = -1`` and column 0 is ``x = -1``. The background is a fresh "QR code" per skill: a
13 x 13 pattern ``B`` of fair coin flips coloured by two random colours in ``[0.1, 0.7]^3``,
``bg = B c_1 + (1 - B) c_2``. A position ``p`` in ``[-1, 1]^2`` has the grid coordinate
``g = (p + 1) / 2 * 12``; its four surrounding pixels get bilinear weights that sum to one,
computed as the product of the tent functions ``max(0, 1 - |g - index|)`` along rows and columns
(which is exactly bilinear interpolation's weights, also on the grid's edges).

Choices where the spec is silent: ``B = 1`` where the uniform pattern noise is below 0.5; colour
noise ``u`` becomes ``0.1 + 0.6 u``; intermediate observations of a rollout reuse the one
background drawn per skill (only the last one is ever observed).
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace

from environments.base import NoiseSpec

SIZE = 13
CHANNELS = 3
IMAGE_SHAPE = (SIZE, SIZE, CHANNELS)
OBS_DIM = SIZE * SIZE * CHANNELS
COLOUR_LOW = 0.1
COLOUR_HIGH = 0.7
BACKGROUND_NOISE = {
    "pattern": NoiseSpec(shape=(SIZE, SIZE), kind="uniform"),
    "colours": NoiseSpec(shape=(2, CHANNELS), kind="uniform"),
}


def background(noise: dict[str, Any], dtype: Any) -> Any:
    """The QR-code backgrounds ``[batch, 13, 13, 3]`` of the noise ``pattern`` and ``colours``."""
    xp = array_namespace(noise["pattern"])
    pattern = xp.astype(noise["pattern"] < 0.5, dtype)[..., None]
    colours = COLOUR_LOW + (COLOUR_HIGH - COLOUR_LOW) * xp.astype(noise["colours"], dtype)
    first = colours[:, None, None, 0, :]
    second = colours[:, None, None, 1, :]
    return pattern * first + (1 - pattern) * second


def bilinear_weights(position: Any) -> Any:
    """Per-pixel weights ``[batch, 13, 13, 1]`` of positions ``[batch, 2]`` (x, y) in [-1, 1]."""
    xp = array_namespace(position)
    grid = (position + 1) / 2 * (SIZE - 1)
    index = xp.astype(xp.arange(SIZE), position.dtype)
    along_x = xp.clip(1 - xp.abs(grid[:, 0:1] - index), 0, 1)
    along_y = xp.clip(1 - xp.abs(grid[:, 1:2] - index), 0, 1)
    return (along_y[:, :, None] * along_x[:, None, :])[..., None]


def draw_agent(image: Any, position: Any) -> Any:
    """Blend the agent in white: ``image (1 - w) + w``."""
    weights = bilinear_weights(position)
    return image * (1 - weights) + weights


def draw_object(image: Any, position: Any) -> Any:
    """Blend the object in black: ``image (1 - v)``."""
    return image * (1 - bilinear_weights(position))


def flatten(image: Any) -> Any:
    """``[batch, 13, 13, 3]`` to the observation ``[batch, 507]`` (row-major)."""
    xp = array_namespace(image)
    return xp.reshape(image, (image.shape[0], OBS_DIM))


def mean_background(batch: int, xp: Any, dtype: Any) -> Any:
    """The expected background (every value 0.4), used to draw the fixed start observation."""
    return xp.full((batch, SIZE, SIZE, CHANNELS), (COLOUR_LOW + COLOUR_HIGH) / 2, dtype=dtype)
