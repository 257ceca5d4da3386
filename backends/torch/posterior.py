"""The evaluation protocol's posterior fit with torch: a fresh ``q(u | s_n)`` trained by Adam.

The same fit as ``backends/jax/posterior.py`` (the interface :mod:`opeb_cli.evaluation` calls):
a ReLU MLP ``HIDDEN`` wide ending in a Gaussian head (mean, log std), weights and biases uniform in
``+-1/sqrt(fan_in)``, Adam with step ``LEARNING_RATE`` on random minibatches (drawn with
replacement), and the parameters with the best mean validation log-likelihood, checked every
``eval_every`` steps, kept. Image observations first pass the pointwise convolutional encoder
with a spatial soft-argmax of :func:`backends.core.pixel_encoder_apply`. Everything random comes
from a ``torch.Generator`` seeded with ``seed``: the numbers are deterministic for a seed, but
not those of the JAX fit (another generator); the two agree within the estimate's standard error
(``tests/test_torch_evaluation.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from backends import core
from backends.torch import runtime

HIDDEN = (256, 256, 256)
LEARNING_RATE = 1e-3
ENCODER_CHANNELS = (16, 16)

Layers = list[tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class FittedPosterior:
    """The best parameters found and the step they were found at."""

    params: dict[str, Layers]
    best_step: int
    image_shape: tuple[int, int, int] | None = None

    def log_prob(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-sample ``log q(u | x)`` in nats."""
        with torch.no_grad():
            log_q = _log_prob(
                self.params, _tensor(x), _tensor(u), self.image_shape
            )
        return log_q.numpy().astype(np.float64)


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
    runtime.configure_threads()
    image_shape = tuple(image_shape) if image_shape is not None else None
    generator = torch.Generator().manual_seed(seed)
    features = 2 * ENCODER_CHANNELS[-1] if image_shape else train[0].shape[1]
    params = {"head": _init_mlp(generator, (features, *HIDDEN, 2 * train[1].shape[1]))}
    if image_shape is not None:
        params["encoder"] = _init_mlp(generator, (image_shape[2], *ENCODER_CHANNELS))
    leaves = [tensor for layers in params.values() for layer in layers for tensor in layer]
    for tensor in leaves:
        tensor.requires_grad_(True)
    optimizer = torch.optim.Adam(leaves, lr=LEARNING_RATE, fused=True)
    x, u = _tensor(train[0]), _tensor(train[1])
    x_valid, u_valid = _tensor(valid[0]), _tensor(valid[1])
    best, best_score, best_step = _snapshot(params), -math.inf, 0
    for step in range(1, steps + 1):
        index = torch.randint(0, x.shape[0], (batch,), generator=generator)
        loss = -torch.mean(_log_prob(params, x[index], u[index], image_shape))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % eval_every == 0 or step == steps:
            with torch.no_grad():
                score = float(torch.mean(_log_prob(params, x_valid, u_valid, image_shape)))
            if score > best_score:
                best, best_score, best_step = _snapshot(params), score, step
    return FittedPosterior(best, best_step, image_shape)


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def _snapshot(params: dict[str, Layers]) -> dict[str, Layers]:
    return {
        name: [(w.detach().clone(), b.detach().clone()) for w, b in layers]
        for name, layers in params.items()
    }


def _init_mlp(generator: torch.Generator, sizes: tuple[int, ...]) -> Layers:
    """Weights and biases uniform in ``+-1/sqrt(fan_in)`` (as the JAX fit: see its module)."""
    layers = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(n_in)
        weight = (2.0 * torch.rand(n_in, n_out, generator=generator) - 1.0) * bound
        bias = (2.0 * torch.rand(n_out, generator=generator) - 1.0) * bound
        layers.append((weight, bias))
    return layers


def _log_prob(
    params: dict[str, Layers], x: torch.Tensor, u: torch.Tensor, image_shape
) -> torch.Tensor:
    """Per-sample ``log q(u | x)`` of the posterior network."""
    if image_shape is not None:
        x = core.pixel_encoder_apply(params["encoder"], x, image_shape, detach=torch.Tensor.detach)
    mean, log_std = core.gaussian_head(_mlp(params["head"], x))
    return core.gaussian_log_prob(u, mean, log_std)


def _mlp(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    """The ReLU MLP of :func:`backends.core.mlp_apply`, with torch's fused ``addmm``."""
    h = x
    for index, (weight, bias) in enumerate(layers):
        h = torch.addmm(bias, h, weight)
        if index < len(layers) - 1:
            h = torch.relu(h)
    return h
