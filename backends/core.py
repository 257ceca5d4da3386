"""The math that is the same on every backend, written once against the array API.

Every function takes arrays of one namespace (NumPy, JAX or torch) and calls only that
namespace's own functions, so each backend's autodiff sees through it.

Names (paper symbol -> plain words):
- ``theta``: the skill-conditioned policy's flat parameter vector (``policy``);
- ``l``: the side of the skill cube ``[-l/2, l/2]^d`` (``skill_side``);
- ``eta``: latent-variable model ``p_eta(z_n | a)`` (``latent_model``);
- ``alpha``: abstraction distribution ``p_alpha(z_n | s_n)`` (``abstraction``);
- ``phi``: variational posterior ``q_phi(z | z_n)`` (``posterior``);
- ``gamma``: KL critic ``Q_gamma^KL(a)`` (``kl_critic``).

The reward of a skillset (paper Eq. 6 with Eq. 14, keeping ``H(Z | l)``) is
``R = H(Z|l) + E[log q(z | z_n ~ p_eta(.|a))] - E[Q_KL(a)]``; the reward functions' objective
(Eq. 7) is ``J = E[log q(z | z_n)] - E_replay[KL(p_eta(.|a) || p_alpha(.|s_n))]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from array_api_compat import array_namespace, device

LOG_2PI = math.log(2.0 * math.pi)
LOG_STD_MIN = -9.0
LOG_STD_MAX = 2.0

Array = Any
MLPParams = Sequence[tuple[Array, Array]]


def gaussian_log_prob(x: Array, mean: Array, log_std: Array, summed: bool = True) -> Array:
    """Log-density of a diagonal Gaussian, summed over the last axis (``summed=False``: each
    coordinate's term, whose sum it is)."""
    xp = array_namespace(x, mean, log_std)
    z = (x - mean) * xp.exp(-log_std)
    terms = -0.5 * z * z - log_std - 0.5 * LOG_2PI
    return xp.sum(terms, axis=-1) if summed else terms


def truncated_gaussian_log_prob(
    x: Array,
    mean: Array,
    log_std: Array,
    half_width: float,
    log_ndtr: Callable[[Array], Array],
    truncation: Array | float = 1.0,
    summed: bool = True,
) -> Array:
    """Log-density of a diagonal Gaussian truncated to ``[-half_width, half_width]`` per axis
    (renormalised there), summed over the last axis (``summed=False``: per coordinate); ``x``
    lies in the box.

    It is the Gaussian's log-density minus the log of its mass inside the box
    (:func:`box_log_mass`), so for the same ``mean`` and ``log_std`` it is never lower, and a
    wide one tends to the uniform density of the box. ``log_ndtr`` is the namespace's
    ``log Phi`` (``jax.scipy.special.log_ndtr``, ``torch.special.log_ndtr``), which the array API
    does not offer. ``truncation`` weighs the mass term: 1 is the truncated density, 0 the plain
    Gaussian's (what a posterior fit's first steps descend).
    """
    mass = box_log_mass(mean, log_std, half_width, log_ndtr, summed)
    return gaussian_log_prob(x, mean, log_std, summed) - truncation * mass


def posterior_log_prob(
    u: Array,
    mean: Array,
    log_std: Array,
    head: str,
    half_width: float,
    log_ndtr: Callable[[Array], Array],
    truncation: Array | float = 1.0,
    summed: bool = True,
) -> Array:
    """The evaluation posterior's log-density of ``u`` by its family ``head``: ``gaussian``, or
    ``truncated`` to the box (:func:`truncated_gaussian_log_prob`, with its ``truncation``);
    ``summed=False`` gives each skill coordinate's term (the posterior is diagonal, so the
    log-density is their sum)."""
    if head == "truncated":
        return truncated_gaussian_log_prob(
            u, mean, log_std, half_width, log_ndtr, truncation, summed
        )
    return gaussian_log_prob(u, mean, log_std, summed)


def box_log_mass(
    mean: Array,
    log_std: Array,
    half_width: float,
    log_ndtr: Callable[[Array], Array],
    summed: bool = True,
) -> Array:
    """Log of a diagonal Gaussian's mass inside ``[-half_width, half_width]^d`` (last axis;
    ``summed=False``: each coordinate's interval)."""
    xp = array_namespace(mean, log_std)
    inv_std = xp.exp(-log_std)
    low = (-half_width - mean) * inv_std
    high = (half_width - mean) * inv_std
    per_axis = interval_log_mass(low, high, log_ndtr)
    return xp.sum(per_axis, axis=-1) if summed else per_axis


def interval_log_mass(low: Array, high: Array, log_ndtr: Callable[[Array], Array]) -> Array:
    """``log(Phi(high) - Phi(low))`` elementwise for ``low < high``, accurate in both tails.

    An interval in the upper tail is mirrored into the lower one (``Phi(-low) - Phi(-high)``,
    the same mass), where ``log Phi`` keeps its precision; the mirroring acts on the arguments,
    so no branch that is not taken can put a NaN into the gradient.
    """
    xp = array_namespace(low, high)
    mirror = low > 0
    low, high = xp.where(mirror, -high, low), xp.where(mirror, -low, high)
    # both bounds through one call: on a CPU, XLA runs each of log_ndtr's many small kernels
    # at a fixed cost, and one call on the pair took about a quarter off a head step of the
    # image fit (measured; docs/evaluation.md, "Is it converged?")
    log_high, log_low = log_ndtr(xp.stack([high, low]))
    return log_high + xp.log(-xp.expm1(log_low - log_high))


def gaussian_kl(mean_p: Array, log_std_p: Array, mean_q: Array, log_std_q: Array) -> Array:
    """Closed-form ``KL(N_p || N_q)`` of two diagonal Gaussians, summed over the last axis."""
    xp = array_namespace(mean_p, log_std_p, mean_q, log_std_q)
    ratio = xp.exp(2.0 * (log_std_p - log_std_q))
    diff = (mean_p - mean_q) * xp.exp(-log_std_q)
    return xp.sum(0.5 * (ratio + diff * diff - 1.0) - (log_std_p - log_std_q), axis=-1)


def gaussian_kl_one_sample(
    sample: Array, mean_p: Array, log_std_p: Array, mean_q: Array, log_std_q: Array
) -> Array:
    """Eq. 7's one-sample estimate ``log p(z_n) - log q(z_n)`` with ``z_n ~ p``."""
    return gaussian_log_prob(sample, mean_p, log_std_p) - gaussian_log_prob(
        sample, mean_q, log_std_q
    )


def balanced_kl(
    kl_fn: Any,
    p: tuple[Array, ...],
    q: tuple[Array, ...],
    balance: float,
    detach: Any,
) -> Array:
    """``kl_fn(*p, *q)`` with its gradient split between the two sides (KL balancing).

    The value is ``kl_fn``'s. The gradient reaching ``p`` (the latent model's side) is scaled by
    ``2 (1 - balance)`` and the one reaching ``q`` (the abstraction's side) by ``2 balance``, so
    ``balance = 0.5`` is the plain KL's gradient and a larger one moves the abstraction towards
    the latent model faster than the latent model is pulled back (DreamerV2's KL balancing;
    ``reward.kl_balance``). ``detach`` is the framework's stop-gradient.
    """
    plain = kl_fn(*p, *q)
    if balance == 0.5:
        return plain
    to_p = kl_fn(*p, *(detach(x) for x in q))
    to_q = kl_fn(*(detach(x) for x in p), *q)
    return (
        detach(plain)
        + 2.0 * (1.0 - balance) * (to_p - detach(to_p))
        + 2.0 * balance * (to_q - detach(to_q))
    )


def skill_entropy(skill_dim: int, side: Array) -> Array:
    """``H(Z | l) = d log l`` of the uniform skill cube of side ``l``."""
    xp = array_namespace(side)
    return skill_dim * xp.log(side)


def skill_log_prob(unit_log_prob: Array, skill_dim: int, side: Array) -> Array:
    """``log q(z)`` from the log-density of ``u = z / l`` (the networks' normalised skill)."""
    return unit_log_prob - skill_entropy(skill_dim, side)


def reward(h_z: Array, mean_log_q: Array, mean_kl: Array) -> Array:
    """The reward of a skillset, Eq. 6 / Eq. 14 with ``H(Z|l)`` kept."""
    return h_z + mean_log_q - mean_kl


def reward_function_objective(
    mean_log_q: Array,
    mean_replay_kl: Array,
    kl_weight: Array | float = 1.0,
    free_nats: Array | float = 0.0,
) -> Array:
    """Eq. 7: what the latent model, abstraction and posterior maximise (``kl_weight`` is 1
    except during the warm-up of :func:`kl_weight`).

    ``free_nats`` (``reward.kl_free_nats``): a mean replay KL below it costs nothing, so the latent
    model may carry that much information about the actions before the abstraction has learned
    to follow (the "free bits" of VAEs against posterior collapse)."""
    if not isinstance(free_nats, float | int) or free_nats > 0:
        xp = array_namespace(mean_replay_kl)
        floor = xp.asarray(free_nats, dtype=mean_replay_kl.dtype)
        mean_replay_kl = xp.maximum(mean_replay_kl, floor)
    return mean_log_q - kl_weight * mean_replay_kl


def kl_weight(steps_taken: Array, warmup_steps: int, start: float) -> Array | float:
    """The replay KL's weight in Eq. 7 after ``steps_taken`` steps of the shared reward
    networks: from ``start`` up to 1, linearly over ``warmup_steps`` steps (``reward.kl_warmup_*``).

    A weak start lets the latent model carry information about the actions before the KL to a
    still-uninformed abstraction pulls it back (the collapse ``docs/algorithm.md`` records).
    """
    if warmup_steps <= 0:
        return 1.0
    xp = array_namespace(steps_taken)
    return xp.minimum(start + (1.0 - start) * steps_taken / warmup_steps, 1.0)


def free_nats(steps_taken: Array, free: float, steps: int) -> Array | float:
    """The replay KL Eq. 7 does not charge after ``steps_taken`` steps of the shared reward
    networks: ``free`` nats (``reward.kl_free_nats``), falling linearly to 0 over ``steps``
    (``reward.kl_free_steps``; 0 keeps it constant).

    Measured on four-rooms (``docs/algorithm.md``, "Why some seeds stall"): without it, the latent
    model of some seeds stays uninformative (replay KL and ``log q`` both near 1 nat) while the
    skills already spread over the room.
    """
    if free <= 0:
        return 0.0
    if steps <= 0:
        return free
    xp = array_namespace(steps_taken)
    return free * xp.maximum(1.0 - steps_taken / steps, 0.0)


def mlp_apply(params: MLPParams, x: Array, activation: str = "elu") -> Array:
    """A dense network: ``(W, b)`` layers, ``activation`` between them, linear output."""
    xp = array_namespace(x)
    h = x
    for index, (weight, bias) in enumerate(params):
        h = h @ weight + bias
        if index < len(params) - 1:
            h = _activate(xp, h, activation)
    return h


def _activate(xp: Any, h: Array, activation: str) -> Array:
    if activation == "tanh":
        return xp.tanh(h)
    if activation == "relu":
        return xp.maximum(h, 0.0)
    if activation == "elu":
        return xp.where(h > 0, h, xp.exp(xp.minimum(h, 0.0)) - 1.0)
    if activation == "silu":  # h sigmoid(h)
        return h / (1.0 + xp.exp(-h))
    raise ValueError(f"unknown activation {activation!r}")


def _identity(x: Array) -> Array:
    return x


def spatial_soft_argmax(
    maps: Array, rows: int, cols: int, detach: Callable[[Array], Array] = _identity
) -> Array:
    """Feature maps ``[batch, rows * cols, C]`` to expected coordinates ``[batch, 2C]``.

    Each channel's softmax over the pixels (row-major) weighs the pixel coordinates in [-1, 1]
    (column: x, row: y); the output holds the C x-coordinates, then the C y-coordinates.
    ``detach`` is the framework's stop-gradient: the softmax does not depend on the shift by the
    maximum, and differentiating through that maximum doubles the encoder's cost (measured).
    """
    xp = array_namespace(maps)
    shifted = maps - detach(xp.max(maps, axis=1, keepdims=True))
    weights = xp.exp(shifted)
    weights = weights / xp.sum(weights, axis=1, keepdims=True)
    where = device(maps)  # a GPU tensor's grid must be made on its GPU (None under jax.jit)
    grids = pixel_grid(xp, rows, cols, maps.dtype, where)
    grid_x, grid_y = (xp.reshape(grid, (1, rows * cols, 1)) for grid in grids)
    return xp.concat([xp.sum(weights * grid_x, axis=1), xp.sum(weights * grid_y, axis=1)], axis=-1)


def pixel_grid(xp: Any, rows: int, cols: int, dtype: Any, where: Any = None) -> tuple[Array, Array]:
    """Each pixel's column and row coordinates in [-1, 1], flat row-major ``[rows * cols]``
    each: the grid of :func:`spatial_soft_argmax` (and of the blend maps' centroids,
    :func:`opeb_cli.blend_maps.map_moments`)."""
    xs = xp.linspace(-1.0, 1.0, cols, dtype=dtype, device=where)
    ys = xp.linspace(-1.0, 1.0, rows, dtype=dtype, device=where)
    grid_x = xp.reshape(xp.broadcast_to(xs[None, :], (rows, cols)), (rows * cols,))
    grid_y = xp.reshape(xp.broadcast_to(ys[:, None], (rows, cols)), (rows * cols,))
    return grid_x, grid_y


def pixel_encoder_apply(
    params: MLPParams,
    x: Array,
    image_shape: Sequence[int],
    activation: str = "relu",
    detach: Callable[[Array], Array] = _identity,
    log_scale: Array | None = None,
) -> Array:
    """Flat images ``[batch, rows * cols * channels]`` to feature coordinates ``[batch, 2C]``.

    A pointwise convolutional encoder: the dense ``(W, b)`` layers act on every pixel's channels
    (1x1 convolutions, the activation after each), then :func:`spatial_soft_argmax` gives each
    output channel's expected position. It finds sprites told apart by colour on any background.
    ``log_scale`` (``[C]``, optional) multiplies each map by ``exp(log_scale)`` first
    (:func:`scale_maps`).
    """
    xp = array_namespace(x)
    rows, cols, channels = (int(n) for n in image_shape)
    h = xp.reshape(x, (x.shape[0], rows * cols, channels))
    for weight, bias in params:
        h = with_image_statistics(xp, h, int(weight.shape[0]))
        h = _activate(xp, h @ weight + bias, activation)
    return spatial_soft_argmax(scale_maps(h, log_scale), rows, cols, detach)


def scale_maps(maps: Array, log_scale: Array | None) -> Array:
    """Each of the C maps ``[batch, pixels, C]`` times its learned ``exp(log_scale)``.

    The same family of encoders (the last layer's weights and bias could carry the factor), but
    a step of Adam now changes a map's sharpness by a factor, not by a fixed amount, so the
    soft-argmax can sharpen onto a sprite in a few hundred steps instead of thousands
    (``docs/evaluation.md``, "A learned scale of each map"). ``None``: the maps as they are.
    """
    if log_scale is None:
        return maps
    return maps * array_namespace(maps).exp(log_scale)


def posterior_features(
    params: dict[str, MLPParams],
    x: Array,
    image_shape: Sequence[int] | None,
    encoder: str,
    detach: Callable[[Array], Array] = _identity,
) -> Array:
    """The evaluation posterior's input: flat observations as they are; images through its
    encoder, ``pointwise`` (:func:`pixel_encoder_apply` of ``params["encoder"]``), ``keypoints``
    (:func:`keypoint_encoder_apply` of ``params["encoder"]``) or ``both`` side by side (the
    pointwise ``params["encoder"]``, then the keypoints of ``params["keypoints"]``). With
    ``params["map_scales"]``, one pair ``(first, second)``, each encoder's maps are scaled by
    its learned factors before the soft-argmax (``second`` is the keypoint encoder's of
    ``both``; unused otherwise)."""
    if image_shape is None:
        return x
    pixels = math.prod(int(n) for n in image_shape)
    if x.shape[1] > pixels:  # columns after the image: features the head reads as they are
        encoded = posterior_features(params, x[:, :pixels], image_shape, encoder, detach)
        return array_namespace(x).concat([encoded, x[:, pixels:]], axis=-1)
    # the optional per-map log scales (:func:`scale_maps`): the first encoder's, then the
    # keypoint encoder's of ``both``
    first, second = params["map_scales"][0] if "map_scales" in params else (None, None)
    if encoder == "both":
        return side_by_side_features(
            params["encoder"], params["keypoints"], x, image_shape, detach, (first, second)
        )
    if encoder == "keypoints":
        return keypoint_encoder_apply(params["encoder"], x, image_shape, detach, first)
    return pixel_encoder_apply(params["encoder"], x, image_shape, detach=detach, log_scale=first)


def side_by_side_features(
    pointwise: MLPParams,
    keypoints: MLPParams | None,
    x: Array,
    image_shape: Sequence[int],
    detach: Callable[[Array], Array] = _identity,
    log_scales: tuple[Array | None, Array | None] = (None, None),
) -> Array:
    """Flat images to the pointwise encoder's coordinates, then (unless ``keypoints`` is None)
    the keypoint encoder's keypoints and peaks: what the evaluator's ``both`` posterior and the
    training abstraction with ``reward.abstraction_keypoints`` read. ``log_scales``: each
    encoder's per-map log scales (:func:`scale_maps`), or None."""
    features = pixel_encoder_apply(
        pointwise, x, image_shape, detach=detach, log_scale=log_scales[0]
    )
    if keypoints is None:
        return features
    extra = keypoint_encoder_apply(keypoints, x, image_shape, detach, log_scales[1])
    return array_namespace(x).concat([features, extra], axis=-1)


def keypoint_features(
    maps: Array, rows: int, cols: int, detach: Callable[[Array], Array] = _identity
) -> Array:
    """Feature maps ``[batch, rows * cols, K]`` to keypoints and their peaks ``[batch, 3K]``.

    The K x-coordinates and K y-coordinates of :func:`spatial_soft_argmax`, then each map's
    peak value (its maximum over the pixels): where a feature is, and how strongly it is there,
    so a map can tell an object that is present from one that is not.
    """
    xp = array_namespace(maps)
    peaks = xp.max(maps, axis=1)
    return xp.concat([spatial_soft_argmax(maps, rows, cols, detach), peaks], axis=-1)


def keypoint_encoder_apply(
    params: MLPParams,
    x: Array,
    image_shape: Sequence[int],
    detach: Callable[[Array], Array] = _identity,
    log_scale: Array | None = None,
) -> Array:
    """Flat images ``[batch, rows * cols * channels]`` to keypoints and peaks ``[batch, 3K]``.

    Convolutions with zero ('same') padding, ReLU between them and none after the last: a layer
    whose weight is ``[3, 3, in, out]`` is a 3x3 convolution (a cross-correlation, as ``conv2d``
    computes), one whose weight is ``[in, out]`` a 1x1 convolution. The last layer's K maps go
    to :func:`keypoint_features` (scaled by ``exp(log_scale)`` first, if given:
    :func:`scale_maps`). Unlike :func:`pixel_encoder_apply`, a 3x3 layer sees each pixel's
    neighbours, so it can set a sprite apart from a background of similar colours.
    """
    xp = array_namespace(x)
    rows, cols, channels = (int(n) for n in image_shape)
    h = xp.reshape(x, (x.shape[0], rows, cols, channels))
    for index, (weight, bias) in enumerate(params):
        h = with_image_statistics(xp, h, int(weight.shape[-2]))
        if weight.ndim == 4:
            h = _patches3x3(xp, h)
            weight = xp.reshape(weight, (9 * weight.shape[2], weight.shape[3]))
        h = h @ weight + bias
        if index < len(params) - 1:
            h = xp.maximum(h, 0.0)
    maps = xp.reshape(h, (h.shape[0], rows * cols, h.shape[-1]))
    return keypoint_features(scale_maps(maps, log_scale), rows, cols, detach)


def with_image_statistics(xp: Any, h: Array, in_channels: int) -> Array:
    """Maps ``[batch, pixels..., C]`` (the pixels flat or as rows and columns) as they are, or
    (when the layer about to read them takes ``in_channels = 2 C``) followed by each image's
    own standardisation of them (instance normalisation: per image and channel, minus its mean
    over the pixels, over its std), so the
    layer can read a pixel against the colours of its own image. The evaluation posterior's
    ``image_statistics`` sets which layers take them (:mod:`opeb_cli.posterior_fit`); the
    training abstraction's encoders never do."""
    if in_channels == h.shape[-1]:
        return h
    pixels = tuple(range(1, h.ndim - 1))
    centred = h - xp.mean(h, axis=pixels, keepdims=True)
    std = xp.sqrt(xp.mean(centred * centred, axis=pixels, keepdims=True) + 1e-6)
    return xp.concat([h, centred / std], axis=-1)


def _patches3x3(xp: Any, h: Array) -> Array:
    """Each pixel's 3x3 neighbourhood ``[batch, rows, cols, 9 C]`` (row offset, column offset,
    channel), zero outside the image."""
    batch, rows, cols, channels = h.shape
    where = device(h)
    zero_row = xp.zeros((batch, 1, cols, channels), dtype=h.dtype, device=where)
    h = xp.concat([zero_row, h, zero_row], axis=1)
    zero_col = xp.zeros((batch, rows + 2, 1, channels), dtype=h.dtype, device=where)
    h = xp.concat([zero_col, h, zero_col], axis=2)
    shifted = [h[:, dy : dy + rows, dx : dx + cols, :] for dy in range(3) for dx in range(3)]
    return xp.concat(shifted, axis=-1)


def gaussian_head(out: Array) -> tuple[Array, Array]:
    """Split a network output into a mean and a clipped log std (halves of the last axis)."""
    xp = array_namespace(out)
    half = out.shape[-1] // 2
    return out[..., :half], xp.clip(out[..., half:], LOG_STD_MIN, LOG_STD_MAX)


def latent_head(out: Array, min_log_std: float = LOG_STD_MIN) -> tuple[Array, Array]:
    """The Gaussian over ``z_n`` of the latent model and the abstraction.

    Its mean is squashed into ``[-1, 1]`` and its log std clipped below at ``min_log_std``, so the
    latent channel has a finite resolution: an over-sharp latent model can no longer buy
    posterior log-likelihood with KL one for one (see ``reward.latent_min_log_std``).
    """
    xp = array_namespace(out)
    mean, log_std = gaussian_head(out)
    return xp.tanh(mean), xp.clip(log_std, min_log_std, LOG_STD_MAX)


def layer_shapes(sizes: Sequence[int]) -> list[tuple[tuple[int, int], tuple[int]]]:
    """Shapes of ``(W, b)`` for a dense network with layer widths ``sizes``."""
    return [((n_in, n_out), (n_out,)) for n_in, n_out in zip(sizes[:-1], sizes[1:])]


def count_parameters(sizes: Sequence[int]) -> int:
    """Number of scalars in a dense network with layer widths ``sizes``."""
    return sum(n_in * n_out + n_out for n_in, n_out in zip(sizes[:-1], sizes[1:]))


def unflatten(theta: Array, sizes: Sequence[int]) -> list[tuple[Array, Array]]:
    """Cut a flat parameter vector (last axis) into ``(W, b)`` layers of a dense network."""
    xp = array_namespace(theta)
    layers, start = [], 0
    lead = theta.shape[:-1]
    for w_shape, b_shape in layer_shapes(sizes):
        n_w = w_shape[0] * w_shape[1]
        weight = xp.reshape(theta[..., start : start + n_w], (*lead, *w_shape))
        start += n_w
        bias = theta[..., start : start + b_shape[0]]
        start += b_shape[0]
        layers.append((weight, bias))
    return layers


def policy_actions(
    theta: Array,
    sizes: Sequence[int],
    s0: Array,
    z: Array,
    action_low: Array,
    action_high: Array,
    activation: str = "tanh",
) -> Array:
    """The greedy open-loop action ``a = pi(s0, z; theta)``, squashed into its bounds.

    ``theta`` is flat, ``z`` is ``[batch, d]`` (raw skills, so the skill side ``l`` matters),
    ``s0`` is ``[obs_dim]``; returns ``[batch, action_dim]``.
    """
    xp = array_namespace(theta, z)
    batch = z.shape[0]
    s0_batch = xp.broadcast_to(xp.reshape(s0, (1, s0.shape[-1])), (batch, s0.shape[-1]))
    x = xp.concat([s0_batch, z], axis=-1)
    out = mlp_apply(unflatten(theta, sizes), x, activation)
    mid = 0.5 * (action_high + action_low)
    half = 0.5 * (action_high - action_low)
    return xp.clip(mid + half * xp.tanh(out), action_low, action_high)


# The paper estimator's bandit critics and inner actor (backends/*/paper.py), in normalised
# coordinates: ``vx = (theta~_i - theta_i) / noise`` and ``vl = (log l~ - log l) / side noise``
# around the current skillset, re-centred exactly whenever the skillset moves.

INNER_CRITIC_FEATURES = 4
OUTER_CRITIC_FEATURES = 3


def inner_critic_features(vx: Array, vl: Array) -> Array:
    """``[1, vx, vl, vx vl]`` (last axis): the inner critic ``Q_kappa_i`` is the bilinear
    function ``features @ kappa_i`` of its noisy parameter and the noisy log side.

    No squared terms: in an antithetic block ``vx^2`` and ``vl^2`` are the same for every
    candidate, so their coefficients would only be told apart from the level by the level's
    noise between steps, and each re-centring would carry that noise into the slopes.
    """
    xp = array_namespace(vx, vl)
    return xp.stack([xp.ones_like(vx), vx, vl, vx * vl], axis=-1)


def recentre_inner_critic(
    kappa: Array, dx: Array, dl: Array, dx_per_vl: Array | float = 0.0
) -> Array:
    """``kappa`` ``[..., 4]`` of the same function around a centre moved by ``(dx, dl)``
    (normalised units, per copy): ``Q_new(v) = Q_old(v + (dx, dl))`` exactly.

    ``dx_per_vl`` is a shift of ``vx`` that grows with ``vl`` (``Q_new(vx, vl) = Q_old(vx + dx +
    dx_per_vl vl, vl + dl)``): the critics' ``vx`` is a parameter's offset from the inner actor's
    output at the candidate's own ``l~``, so a step of the actor's slope moves it by that much per
    unit of ``vl``. Exact but for the resulting ``vl^2`` term, which a bilinear critic cannot hold
    (in an antithetic block it is the same for every candidate)."""
    xp = array_namespace(kappa)
    k0, k1, k2, k3 = (kappa[..., j] for j in range(INNER_CRITIC_FEATURES))
    value = k0 + k1 * dx + k2 * dl + k3 * dx * dl
    slope_l = k2 + k3 * dx + (k1 + k3 * dl) * dx_per_vl
    return xp.stack([value, k1 + k3 * dl, slope_l, k3], axis=-1)


def outer_critic_features(vl: Array) -> Array:
    """``[1, vl, vl^2]``: the outer critic ``Q_nu`` is the quadratic ``features @ nu``."""
    xp = array_namespace(vl)
    return xp.stack([xp.ones_like(vl), vl, vl * vl], axis=-1)


def recentre_outer_critic(nu: Array, dl: Array) -> Array:
    """``nu`` ``[3]`` of the same quadratic around a centre moved by ``dl``: exact."""
    xp = array_namespace(nu)
    return xp.stack([nu[0] + nu[1] * dl + nu[2] * dl * dl, nu[1] + 2.0 * nu[2] * dl, nu[2]])


def inner_actor(base: Array, slope: Array, log_side: Array, log_side_ref: float) -> Array:
    """``f_lambda(s0, l) = base + slope (log l - log l_ref)``: the inner actor with one start
    state, a linear network of ``log l`` (``log_side`` broadcasts against the last axis)."""
    return base + slope * (log_side - log_side_ref)


def clip_to_norm(grads: Sequence[Array], max_norm: float) -> list[Array]:
    """``grads`` scaled together by ``min(1, max_norm / |grads|)``, their joint Euclidean norm
    held to at most ``max_norm`` (``policy.max_grad_norm``); ``max_norm`` 0 returns them as they
    are."""
    grads = list(grads)
    if max_norm <= 0 or not grads:
        return grads
    xp = array_namespace(grads[0])
    norm = xp.sqrt(sum(xp.sum(g * g) for g in grads))
    factor = xp.minimum(1.0, max_norm / xp.maximum(norm, 1e-30))
    return [g * factor for g in grads]


def nlms_step(coef: Array, features: Array, targets: Array, lr: float) -> Array:
    """One normalised least-mean-squares step of the fit ``features @ coef ~ targets``.

    The step is divided by the rows' summed squared feature norm, so it is stable for any
    ``0 < lr < 2`` however large a candidate's squared features are.
    """
    xp = array_namespace(coef, features, targets)
    residual = features @ coef - targets
    return coef - lr * (residual @ features) / (xp.sum(features * features) + 1e-12)
