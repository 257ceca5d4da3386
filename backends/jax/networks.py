"""Parameter pytrees for the JAX backend: dense networks as lists of ``(W, b)`` and their init.

The forward passes are the shared ones of :mod:`backends.core`; this module only builds the
arrays. Every reward network takes, after its own input, ``CANDIDATE_FEATURES`` extra inputs that
describe the candidate skillset it scores (the normalised perturbation of the one parameter a
parameter-specific copy owns); the shared networks always see zeros there, so each copy can start
as an exact copy of them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from backends.core import layer_shapes

CANDIDATE_FEATURES = 1
ENCODER = "abstraction_encoder"  # the abstraction's pointwise image encoder, on image tasks
KEYPOINTS = "abstraction_keypoints"  # a 3x3 keypoint encoder beside it (reward.*)
ENCODERS = (ENCODER, KEYPOINTS)  # what the parameter-specific copies share rather than own

Layers = list[tuple[jax.Array, jax.Array]]


def init_mlp(key: jax.Array, sizes: list[int], out_scale: float = 1.0) -> Layers:
    """LeCun-normal weights, zero biases; the output layer scaled by ``out_scale``."""
    layers = []
    shapes = layer_shapes(sizes)
    keys = jax.random.split(key, len(shapes))
    for index, (layer_key, (w_shape, b_shape)) in enumerate(zip(keys, shapes)):
        scale = 1.0 / jnp.sqrt(w_shape[0])
        if index == len(shapes) - 1:
            scale = scale * out_scale
        layers.append(
            (scale * jax.random.normal(layer_key, w_shape), jnp.zeros(b_shape, jnp.float32))
        )
    return layers


def init_reward_networks(
    key: jax.Array,
    action_dim: int,
    obs_dim: int,
    skill_dim: int,
    latent_dim: int,
    hidden: list[int],
    kl_critics: int,
    encoder_sizes: list[int] | None = None,
    keypoint_sizes: list[int] | None = None,
) -> dict:
    """The four reward networks: latent model, abstraction, posterior, KL-critic ensemble.

    With ``encoder_sizes`` (image observations) the abstraction reads ``s_n`` through a
    pointwise image encoder ``abstraction_encoder`` of those widths, whose soft-argmax
    coordinates (twice its last width) replace the observation as the abstraction's input.
    With ``keypoint_sizes`` as well, a keypoint encoder ``abstraction_keypoints`` of those widths
    (:func:`init_keypoint_encoder`) adds its keypoints and peaks (three times its last width).
    """
    k_eta, k_alpha, k_phi, k_gamma, k_enc = jax.random.split(key, 5)
    c = CANDIDATE_FEATURES
    kl_keys = jax.random.split(k_gamma, kl_critics)
    extra = {}
    if encoder_sizes:
        extra[ENCODER] = init_mlp(k_enc, list(encoder_sizes))
        obs_dim = 2 * encoder_sizes[-1]
        if keypoint_sizes:
            extra[KEYPOINTS] = init_keypoint_encoder(jax.random.fold_in(k_enc, 7), keypoint_sizes)
            obs_dim += 3 * keypoint_sizes[-1]
    return {
        **extra,
        "latent_model": _zero_candidate_rows(
            init_mlp(k_eta, [action_dim + c, *hidden, 2 * latent_dim], 0.5), c
        ),
        "abstraction": _zero_candidate_rows(
            init_mlp(k_alpha, [obs_dim + c, *hidden, 2 * latent_dim], 0.5), c
        ),
        "posterior": _zero_candidate_rows(
            init_mlp(k_phi, [latent_dim + c, *hidden, 2 * skill_dim], 0.5), c
        ),
        "kl_critic": jax.vmap(
            lambda k: _zero_candidate_rows(init_mlp(k, [action_dim + c, *hidden, 1], 0.1), c)
        )(kl_keys),
    }


def init_keypoint_encoder(key: jax.Array, sizes: list[int]) -> Layers:
    """A 3x3 convolution ``[3, 3, in, out]`` then 1x1 ones ``[in, out]``, LeCun-normal over each
    layer's fan-in, zero biases (the layout of :func:`backends.core.keypoint_encoder_apply`)."""
    layers = []
    pairs = list(zip(sizes[:-1], sizes[1:]))
    keys = jax.random.split(key, len(pairs))
    for index, (layer_key, (fan_in, fan_out)) in enumerate(zip(keys, pairs)):
        taps = 9 if index == 0 else 1
        weight = jax.random.normal(layer_key, (taps * fan_in, fan_out)) / jnp.sqrt(taps * fan_in)
        if index == 0:
            weight = weight.reshape(3, 3, fan_in, fan_out)
        layers.append((weight, jnp.zeros(fan_out, jnp.float32)))
    return layers


def _zero_candidate_rows(layers: Layers, candidate_features: int) -> Layers:
    weight, bias = layers[0]
    weight = weight.at[-candidate_features:].set(0.0)
    return [(weight, bias), *layers[1:]]
