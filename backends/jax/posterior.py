"""The evaluation protocol's posterior fit with JAX: a fresh ``q(u | s_n)`` trained by Adam.

:mod:`opeb_cli.evaluation` owns the protocol (sampling, split, standardisation, the nats); this
module owns only the fit of its diagonal-Gaussian posterior network, so that every backend can
offer the same fit in its own framework (``fit_posterior`` with this signature). The network is
a ReLU MLP ``HIDDEN`` wide ending in a Gaussian head (mean, log std); it is trained on random
minibatches and the parameters with the best mean validation log-likelihood, checked every
``eval_every`` steps, are kept.

Image observations (``image_shape`` given, the flat ``x`` being row-major ``[row, col,
channel]``) first pass the pointwise convolutional encoder of :func:`backends.core.
pixel_encoder_apply`: ``ENCODER_CHANNELS`` 1x1 ReLU convolutions and a spatial soft-argmax,
which turns each feature map into the expected ``(x, y)`` of its softmax over the pixels; those
coordinates feed the MLP. Measured on ``qr-nav`` (README): a hand-made skillset scores 0.47 nats
with an MLP on the flat image and 3.8 with this encoder (20,000 samples, 2,000 steps); 3x3
kernels (``jax.lax.conv``) cost over ten times as much on CPU.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from backends import core

HIDDEN = (256, 256, 256)
LEARNING_RATE = 1e-3
ENCODER_CHANNELS = (16, 16)


@dataclass(frozen=True)
class FittedPosterior:
    """The best parameters found and the step they were found at."""

    params: Any
    best_step: int
    image_shape: tuple[int, int, int] | None = None

    def log_prob(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats."""
        import jax.numpy as jnp

        log_q = _log_prob(self.params, jnp.asarray(x), jnp.asarray(u), self.image_shape)
        return np.asarray(log_q, dtype=np.float64)


def fit_posterior(
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    seed: int,
    steps: int,
    batch: int,
    eval_every: int,
    image_shape: tuple[int, int, int] | None = None,
) -> FittedPosterior:
    """Adam on ``-log q(u | x)`` from ``train`` ``(x, u)``; keep the best on ``valid``."""
    import jax

    image_shape = tuple(image_shape) if image_shape is not None else None
    features = 2 * ENCODER_CHANNELS[-1] if image_shape else train[0].shape[1]
    sizes = (features, *HIDDEN, 2 * train[1].shape[1])
    tools = _fit_tools(batch, image_shape)
    params, opt_state, data_key = tools.init(jax.random.PRNGKey(seed), sizes)
    best, best_score, best_step, done = params, -math.inf, 0, 0
    chunks = _chunks(steps, eval_every)
    for chunk, chunk_key in zip(chunks, jax.random.split(data_key, len(chunks))):
        params, opt_state = tools.run(params, opt_state, chunk_key, *train, chunk)
        done += chunk
        score = float(tools.mean_log_prob(params, *valid))
        if score > best_score:
            best, best_score, best_step = params, score, done
    return FittedPosterior(jax.tree_util.tree_map(np.asarray, best), best_step, image_shape)


def _chunks(steps: int, every: int) -> list[int]:
    return [every] * (steps // every) + ([steps % every] if steps % every else [])


def _init_mlp(key: Any, sizes: tuple[int, ...]) -> list[tuple[Any, Any]]:
    """Weights and biases uniform in ``+-1/sqrt(fan_in)``.

    Measured: with zero biases the ReLU kinks all start at the origin and the hand-made
    four-rooms skillset needs two to three times as many steps to reach its score.
    """
    import jax

    layers = []
    keys = jax.random.split(key, 2 * (len(sizes) - 1))
    for index, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        bound = 1.0 / math.sqrt(n_in)
        weight = jax.random.uniform(keys[2 * index], (n_in, n_out), minval=-bound, maxval=bound)
        bias = jax.random.uniform(keys[2 * index + 1], (n_out,), minval=-bound, maxval=bound)
        layers.append((weight, bias))
    return layers


def _uniform(key: Any, shape: tuple[int, ...], fan_in: int) -> Any:
    import jax

    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, minval=-bound, maxval=bound)


def _init_encoder(key: Any, image_shape: tuple[int, int, int]) -> list[tuple[Any, Any]]:
    """The pointwise layers ``[in, out]`` and biases, uniform in ``+-1/sqrt(fan_in)``."""
    import jax

    layers, n_in = [], image_shape[2]
    keys = jax.random.split(key, 2 * len(ENCODER_CHANNELS))
    for index, n_out in enumerate(ENCODER_CHANNELS):
        weight = _uniform(keys[2 * index], (n_in, n_out), n_in)
        layers.append((weight, _uniform(keys[2 * index + 1], (n_out,), n_in)))
        n_in = n_out
    return layers


def _log_prob(params: Any, x: Any, u: Any, image_shape: tuple[int, int, int] | None = None) -> Any:
    """Per-sample ``log q(u | x)`` of the posterior network."""
    import jax

    if image_shape is not None:
        x = core.pixel_encoder_apply(
            params["encoder"], x, image_shape, detach=jax.lax.stop_gradient
        )
        params = params["head"]
    mean, log_std = core.gaussian_head(core.mlp_apply(params, x, "relu"))
    return core.gaussian_log_prob(u, mean, log_std)


@dataclass(frozen=True)
class _FitTools:
    init: Any
    run: Any
    mean_log_prob: Any


@functools.cache
def _fit_tools(batch: int, image_shape: tuple[int, int, int] | None) -> _FitTools:
    """The jitted initialisation, training chunk and validation score, built once per batch."""
    import jax
    import jax.numpy as jnp
    import optax

    optimizer = optax.adam(LEARNING_RATE)

    @functools.partial(jax.jit, static_argnums=1)
    def init(key: Any, sizes: tuple[int, ...]) -> Any:
        init_key, encoder_key, data_key = jax.random.split(key, 3)
        params = _init_mlp(init_key, sizes)
        if image_shape is not None:
            params = {"encoder": _init_encoder(encoder_key, image_shape), "head": params}
        return params, optimizer.init(params), data_key

    def loss(params: Any, x: Any, u: Any) -> Any:
        return -jnp.mean(_log_prob(params, x, u, image_shape))

    def step(carry: Any, key: Any, x: Any, u: Any) -> tuple[Any, None]:
        params, opt_state = carry
        index = jax.random.randint(key, (batch,), 0, x.shape[0])
        grads = jax.grad(loss)(params, x[index], u[index])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    @functools.partial(jax.jit, static_argnums=5)
    def run(params: Any, opt_state: Any, key: Any, x: Any, u: Any, n_steps: int) -> Any:
        body = functools.partial(step, x=x, u=u)
        carry, _ = jax.lax.scan(body, (params, opt_state), jax.random.split(key, n_steps))
        return carry

    mean_log_prob = jax.jit(lambda params, x, u: jnp.mean(_log_prob(params, x, u, image_shape)))
    return _FitTools(init=init, run=run, mean_log_prob=mean_log_prob)
