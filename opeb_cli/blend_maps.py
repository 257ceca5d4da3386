"""Each image's pixels read as pure colours blended over the image's own most frequent colours.

The image tasks draw their sprites by alpha-blending a pure colour (the white agent, the black
object) over a background of two flat colours redrawn for every skill. A convolution learns to
undo that blend only slowly: after 2,000 steps the image fit read a ``qr-nav`` skillset 1.4 nats
below the same fit on the rollouts' true positions, and the gap closed when each pixel's
background was known (``docs/evaluation.md``, "Each pixel as a blend over its image's colours").

This module computes that reading without learning it. For each image, its ``palette`` is its
``count`` most frequent colours (pixels quantised to 1/1023 per channel to find equal colours;
each palette entry is the exact colour of the first pixel that has it). For each pixel ``x``,
each corner ``s`` of the colour cube ``[0, 1]^C`` (the ``2^C`` pure colours) and each palette
colour ``P``, the fraction ``w = clip((x - P).(s - P) / |s - P|^2, 0, 1)`` is how much of ``s``
blended over ``P`` comes nearest ``x``, with the residual ``|x - P - w (s - P)|``; a pixel's map
value for ``s`` is the ``w`` of the palette colour with the smaller residual, or 0 where even that
residual exceeds :data:`TOLERANCE`. A background pixel reads 0 on every map, a pixel under a white
sprite reads the sprite's bilinear weight on the white map.

The maps are a deterministic function of each image alone (no other image, no skill, no
ground truth), so a posterior that reads them still bounds ``I(Z; S_n)`` from below. Only the
maps that light up are read (:func:`active_maps`); on images that are not sprites blended over a
few flat colours none does, or on images of more than :data:`MAX_CHANNELS` channels none is made,
and the fit's learned encoders, which read the pixels in any case, do the work alone.
:func:`map_moments` sums each lit map up per image: its mass and linear centroid, a sprite's
position when the map is its bilinear weights.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

from backends.core import pixel_grid

TOLERANCE = 0.02  # the largest colour residual a blend may leave and still be read (per pixel)
MAX_CHANNELS = 3  # 2^C maps: the RGB (or grey) cube's corners
QUANTUM = 1023  # colours equal after rounding to 1/1023 per channel count as one
CHUNK = 2000  # images handled at once (a chunk's blends take about CHUNK x 100 KB)
# A map is read only if it lights up (is above 0) on at least this share of the pixels the
# busiest map lights up on: a sprite's own colour lights its map on every image, while a small
# blend also fits other pure colours within the tolerance now and then (on qr-nav the white map
# lit 2.1% of the pixels, the others 0.01% to 0.21%; on qr-pick-place black and white 2.3%, the
# others at most 0.36%), and each map read costs the encoders' first layers two channels.
ACTIVE_SHARE = 0.25
JUDGED = 5000  # the images (the first of the rows that choose) whose maps decide which are read


class BlendMapsError(ValueError):
    """Images the blend maps cannot read (too many channels)."""


def corners(channels: int) -> np.ndarray:
    """The ``2^C`` pure colours ``[2^C, C]`` of the cube ``[0, 1]^C``, black first, white last."""
    return np.asarray(list(itertools.product((0.0, 1.0), repeat=channels)), np.float32)


def map_count(channels: int) -> int:
    """How many maps images of ``channels`` colour channels get (one per pure colour)."""
    if not 1 <= channels <= MAX_CHANNELS:
        raise BlendMapsError(
            f"blend maps read images of 1 to {MAX_CHANNELS} channels, not {channels}; "
            "fit without them (--fit default:blend_maps=0)"
        )
    return 2**channels


def palette(images: np.ndarray, count: int) -> np.ndarray:
    """Each image's ``count`` most frequent colours ``[n, count, C]`` of ``images [n, pixels, C]``.

    Ties go to the colour whose first pixel comes first; an image with fewer distinct colours
    repeats its first pixel's.
    """
    n, pixels, channels = images.shape
    levels = np.rint(np.clip(images, 0.0, 1.0) * QUANTUM).astype(np.int64)
    key = np.zeros((n, pixels), np.int64)
    for channel in range(channels):
        key = key * (QUANTUM + 1) + levels[..., channel]
    # one np.unique over all images at once: the image's index keeps its colours apart
    offset = (QUANTUM + 1) ** channels
    _, inverse, counts = np.unique(
        key + offset * np.arange(n)[:, None], return_inverse=True, return_counts=True
    )
    frequency = counts[inverse.reshape(n, pixels)]
    rows = np.arange(n)
    chosen = []
    for _ in range(count):
        first = np.argmax(frequency, axis=1)  # the first pixel of the most frequent colour left
        chosen.append(images[rows, first])
        frequency = np.where(key == key[rows, first][:, None], 0, frequency)
    return np.stack(chosen, axis=1)


def blend_maps(
    images: np.ndarray,
    count: int,
    progress: Callable[[int, int], None] | None = None,
    which: np.ndarray | None = None,
) -> np.ndarray:
    """The maps ``[n, pixels, 2^C]`` of ``images [n, pixels, C]`` in [0, 1], against each image's
    ``count`` most frequent colours (see the module's docstring); ``which`` (indices into
    :func:`corners`) computes only those maps. ``progress(done, total)`` is called after each
    chunk of images."""
    images = np.asarray(images, np.float32)
    map_count(images.shape[-1])
    pure = corners(images.shape[-1])
    if which is not None:
        pure = pure[which]
    out = np.zeros((*images.shape[:2], len(pure)), np.float32)
    if not len(pure):
        return out
    for start in range(0, len(images), CHUNK):
        chunk = images[start : start + CHUNK]
        best_w = np.zeros((*chunk.shape[:2], len(pure)), np.float32)
        best_residual = np.full(best_w.shape, np.inf, np.float32)
        for colour in np.moveaxis(palette(chunk, count), 1, 0):  # [n, C], one palette entry
            towards = pure[None, :, :] - colour[:, None, :]  # [n, corners, C]: s - P
            length2 = np.sum(towards * towards, axis=-1)[:, None, :]  # [n, 1, corners]
            offset = chunk - colour[:, None, :]  # [n, pixels, C]: x - P
            along = offset @ np.swapaxes(towards, 1, 2)  # [n, pixels, corners]: (x - P).(s - P)
            w = np.clip(along / np.maximum(length2, 1e-12), 0.0, 1.0)
            # |x - P - w (s - P)|^2 expanded, so nothing of size pixels x corners x C is made
            left2 = np.sum(offset * offset, axis=-1, keepdims=True) - 2 * w * along
            residual = np.sqrt(np.maximum(left2 + w * w * length2, 0.0))
            # a palette colour that is itself the pure colour cannot blend towards it
            residual = np.where(length2 > 1e-12, residual, np.inf)
            better = residual < best_residual
            best_w = np.where(better, w, best_w)
            best_residual = np.where(better, residual, best_residual)
        out[start : start + len(chunk)] = np.where(best_residual <= TOLERANCE, best_w, 0.0)
        if progress is not None:
            progress(start + len(chunk), len(images))
    return out


def active_maps(maps: np.ndarray) -> np.ndarray:
    """The indices of the maps ``[n, pixels, K]`` worth reading: those above 0 on at least
    :data:`ACTIVE_SHARE` as many pixels as the busiest one, and on at least one pixel an image
    on average (a sprite drawn on every image lights that many; on images that are not blends
    over a few flat colours no map does, and the images are read as they are)."""
    lit = np.mean(maps > 0, axis=(0, 1))
    busy = lit * maps.shape[1] >= 1.0
    return np.flatnonzero(busy & (lit >= ACTIVE_SHARE * lit.max(initial=0.0)))


def with_blend_maps(
    s_n: np.ndarray,
    image_shape: tuple[int, int, int],
    count: int,
    chooser: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, tuple[int, int, int], list[list[float]]]:
    """Flat images ``[n, rows * cols * C]`` with their active maps (:func:`active_maps`, judged
    on the images of the rows ``chooser``, else all) appended to every pixel's channels; the new
    image shape; and the pure colours whose maps were kept (none: the images as they were, as
    for images of more than :data:`MAX_CHANNELS` channels)."""
    rows, cols, channels = image_shape
    if channels > MAX_CHANNELS:  # no pure colours to read: the images as they are
        return np.asarray(s_n, np.float32), image_shape, []
    images = np.asarray(s_n, np.float32).reshape(len(s_n), rows * cols, channels)
    judged = np.arange(len(images)) if chooser is None else np.asarray(chooser)
    # every map of a few thousand images decides which maps all the images get
    kept = active_maps(blend_maps(images[judged[:JUDGED]], count))
    if not len(kept):  # nothing lights up: the images as they are
        return images.reshape(len(s_n), -1), image_shape, []
    maps = blend_maps(images, count, progress, kept)
    joined = np.concatenate([images, maps], axis=-1)
    colours = corners(channels)[kept].tolist()
    return joined.reshape(len(s_n), -1), (rows, cols, channels + len(kept)), colours


def map_moments(joined: np.ndarray, image_shape: tuple[int, int, int], maps: int) -> np.ndarray:
    """Per image, each of the last ``maps`` channels' mass (its mean over the pixels) and linear
    centroid (column, then row, in [-1, 1] on :func:`backends.core.pixel_grid`, the soft-argmax's;
    0 where the map is dark): ``[n, 3 maps]``, masses first. A sprite of a pure colour drawn
    with bilinear weights has its map's centroid at its position."""
    rows, cols, channels = image_shape
    images = np.asarray(joined, np.float32).reshape(len(joined), rows * cols, channels)
    weights = images[:, :, channels - maps :]  # [n, pixels, maps]
    grid_x, grid_y = pixel_grid(np, rows, cols, np.float32)
    mass = weights.sum(axis=1)
    safe = np.maximum(mass, 1e-6)
    centre_x = np.einsum("npk,p->nk", weights, grid_x) / safe
    centre_y = np.einsum("npk,p->nk", weights, grid_y) / safe
    return np.concatenate([mass / (rows * cols), centre_x, centre_y], axis=1).astype(np.float32)
