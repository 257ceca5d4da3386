"""The evaluation posterior's steps in JAX (the trainer of :mod:`opeb_cli.posterior_fit`).

The settings, the initial weights, the minibatch indices and the keep-the-best loop are
framework-neutral and live in :mod:`opeb_cli.posterior_fit`; this module runs a chunk of AdamW
steps (and, with ``settings.ema``, the weights' moving average after each, which is then what is
validated and kept) as one jitted ``jax.lax.scan`` over the given indices, and the log-density of
``q(u | x)``: the MLP's Gaussian head, after the image encoder for images (the flat ``x`` being
row-major ``[row, col, channel]``): the pointwise one of :func:`backends.core.pixel_encoder_apply`
or the convolutions of :func:`backends.core.keypoint_encoder_apply`.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from backends import core
from opeb_cli import posterior_fit
from opeb_cli.posterior_fit import FitSettings


def fit_posterior(
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    seed: int,
    settings: FitSettings,
    image_shape: tuple[int, int, int] | None = None,
    progress: posterior_fit.FitProgress | None = None,
) -> posterior_fit.FittedPosterior:
    """AdamW on ``-log q(u | x)`` from ``train`` ``(x, u)``; keep the best on ``valid``."""
    return posterior_fit.fit(
        JaxPosteriorTrainer, train, valid, seed, settings, image_shape, progress
    )


class JaxPosteriorTrainer:
    """Parameters and optimiser state on the default device, stepped by jitted scans."""

    def __init__(
        self,
        params: dict[str, posterior_fit.Layers],
        train: tuple[np.ndarray, np.ndarray],
        valid: tuple[np.ndarray, np.ndarray],
        image_shape: tuple[int, int, int] | None,
        settings: FitSettings,
    ) -> None:
        self._ema = settings.ema > 0.0
        self._tools = _fit_tools(
            image_shape, settings.encoder, settings.weight_decay, self._ema, settings.activation,
            settings.head,
        )
        # an image posterior validates and scores by encoding the images (``features``, block
        # by block), then the head alone: the same two compiled functions as the encoding and
        # the validation of the head's own phase (no compilation of the whole network's density)
        self._head_tools = None if image_shape is None else _fit_tools(
            None, settings.encoder, settings.weight_decay, self._ema, settings.activation,
            settings.head,
        )
        self._params = _on_device(
            {name: [(w, b) for w, b in layers] for name, layers in params.items()}
        )
        # the weights' average starts at the initial weights (``None`` without an average)
        self._average = self._params if self._ema else None
        self._opt_state = self._tools.init(self._params)
        self._train = _on_device((train[0], train[1]))
        self._valid = _on_device((valid[0], valid[1]))

    def run(
        self, indices: np.ndarray, rates: np.ndarray, decays: np.ndarray, truncation: np.ndarray
    ) -> None:
        self._params, self._opt_state, self._average = self._tools.run(
            self._params, self._opt_state, self._average, *self._train, indices, rates, decays,
            truncation,
        )

    def validation_score(self) -> float:
        tools, params, x = self._head_inputs(self.snapshot(), self._valid[0])
        return float(tools.mean_log_prob(params, x, self._valid[1]))

    def snapshot(self) -> Any:
        # JAX arrays are immutable: later steps build new ones and leave these as they are.
        return self._average if self._ema else self._params

    def log_prob(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        tools, params, x = self._head_inputs(params, x)
        return np.asarray(tools.log_prob(params, x, _on_device(u)), dtype=np.float64)

    def log_prob_terms(self, params: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        tools, params, x = self._head_inputs(params, x)
        return np.asarray(tools.log_prob_terms(params, x, _on_device(u)), dtype=np.float64)

    def _head_inputs(self, params: Any, x: Any) -> tuple[_FitTools, Any, Any]:
        """The tools, parameters and inputs that score ``x``: flat observations as they are;
        images encoded block by block first, then scored by the head alone."""
        if self._head_tools is None:
            return self._tools, params, _on_device(x)
        features = self._tools.features(params, _on_device(x))
        return self._head_tools, {"head": params["head"]}, features

    def features(self, params: Any, x: np.ndarray) -> np.ndarray:
        return np.asarray(self._tools.features(params, _on_device(x)), dtype=np.float32)

    def head_layers(self, params: Any) -> posterior_fit.Layers:
        return [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in params["head"]]


def _on_device(x: Any) -> Any:
    """``x`` on the default device; ``device_put`` moves it without compiling anything
    (``jnp.asarray`` compiles a small function for every new shape)."""
    import jax

    return jax.device_put(x)


def _log_prob(
    params: Any,
    x: Any,
    u: Any,
    image_shape: tuple[int, int, int] | None,
    encoder: str,
    activation: str = "relu",
    head: str = "gaussian",
    truncation: Any = 1.0,
    summed: bool = True,
) -> Any:
    """Per-sample ``log q(u | x)`` of the posterior network (``summed=False``: per skill
    coordinate); with the truncated head, the box's log mass enters with the weight
    ``truncation`` (1: the truncated density, 0: the Gaussian's, as the first steps of a fit
    descend)."""
    import jax
    from jax.scipy.special import log_ndtr

    x = core.posterior_features(params, x, image_shape, encoder, detach=jax.lax.stop_gradient)
    mean, log_std = core.gaussian_head(core.mlp_apply(params["head"], x, activation))
    return core.posterior_log_prob(
        u, mean, log_std, head, posterior_fit.SKILL_HALF_WIDTH, log_ndtr, truncation, summed
    )


class _FitTools:
    """The optimiser and the jitted functions of one image shape, encoder, weight decay, moving
    average (or none), activation and head, built once."""

    def __init__(
        self,
        image_shape: tuple[int, int, int] | None,
        encoder: str,
        weight_decay: float,
        ema: bool,
        activation: str = "relu",
        head: str = "gaussian",
    ) -> None:
        import jax
        import jax.numpy as jnp
        import optax

        # Adam's direction; the step size of each step comes with its minibatch.
        self.optimizer = optax.scale_by_adam()
        self.init = jax.jit(self.optimizer.init)  # one compilation for the whole state

        def loss(params: Any, x: Any, u: Any, truncation: Any) -> Any:
            log_q = _log_prob(params, x, u, image_shape, encoder, activation, head, truncation)
            return -jnp.mean(log_q)

        def step(carry: Any, draw: Any, x: Any, u: Any) -> tuple[Any, None]:
            params, opt_state, average = carry
            index, rate, decay, truncation = draw
            grads = jax.grad(loss)(params, x[index], u[index], truncation)
            direction, opt_state = self.optimizer.update(grads, opt_state, params)
            # decoupled weight decay (AdamW), on biases too, as torch.optim.AdamW does
            params = jax.tree_util.tree_map(
                lambda p, d: p - rate * (d + weight_decay * p), params, direction
            )
            if ema:  # average + (1 - decay) (weights - average): torch's lerp_
                average = jax.tree_util.tree_map(
                    lambda a, p: a + (1.0 - decay) * (p - a), average, params
                )
            return (params, opt_state, average), None

        @jax.jit
        def run(
            params: Any, opt_state: Any, average: Any, x: Any, u: Any, indices: Any,
            rates: Any, decays: Any, truncation: Any,
        ) -> Any:
            body = functools.partial(step, x=x, u=u)
            draws = (indices, rates, decays, truncation)
            carry, _ = jax.lax.scan(body, (params, opt_state, average), draws)
            return carry

        self.run = run
        def log_prob(params: Any, x: Any, u: Any) -> Any:
            return _log_prob(params, x, u, image_shape, encoder, activation, head)

        self.log_prob = jax.jit(log_prob)
        self.log_prob_terms = jax.jit(
            lambda params, x, u: _log_prob(
                params, x, u, image_shape, encoder, activation, head, summed=False
            )
        )
        def features(params: Any, x: Any) -> Any:
            # a block of images at a time (the rows padded to whole blocks): each block's maps
            # stay in the CPU's cache, several times faster per image than one large batch
            rows = x.shape[0]
            blocks = -(-rows // posterior_fit.ENCODE_BLOCK)
            padded = jnp.pad(x, ((0, blocks * posterior_fit.ENCODE_BLOCK - rows), (0, 0)))
            encoded = jax.lax.map(
                lambda block: core.posterior_features(
                    params, block, image_shape, encoder, detach=jax.lax.stop_gradient
                ),
                jnp.reshape(padded, (blocks, posterior_fit.ENCODE_BLOCK, x.shape[1])),
            )
            return jnp.reshape(encoded, (blocks * posterior_fit.ENCODE_BLOCK, -1))[:rows]

        self.features = jax.jit(features)
        self.mean_log_prob = jax.jit(lambda params, x, u: jnp.mean(log_prob(params, x, u)))


@functools.cache
def _fit_tools(
    image_shape: tuple[int, int, int] | None,
    encoder: str,
    weight_decay: float,
    ema: bool,
    activation: str = "relu",
    head: str = "gaussian",
) -> _FitTools:
    return _FitTools(image_shape, encoder, weight_decay, ema, activation, head)
