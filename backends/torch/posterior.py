"""The evaluation posterior's steps in torch (the trainer of :mod:`opeb_cli.posterior_fit`).

The settings, the initial weights, the minibatch indices and the keep-the-best loop are
framework-neutral and live in :mod:`opeb_cli.posterior_fit`; this module runs the AdamW steps
(``torch.optim.AdamW``, fused) over the given indices, with ``settings.ema`` the weights'
moving average after each step (``torch._foreach_lerp_``; then what is validated and kept), and
the log-density of ``q(u | x)``: the MLP's Gaussian head, after the image encoder for images: the
pointwise one of :func:`backends.core.pixel_encoder_apply` or the convolutions of
:func:`backends.core.keypoint_encoder_apply`. From the same start on the same minibatches it follows
the JAX fit up to float32 rounding (``tests/test_torch_evaluation.py``).
"""

from __future__ import annotations

import numpy as np
import torch

from backends import core
from backends.torch import runtime
from backends.torch.networks import from_numpy as _tensor
from opeb_cli import posterior_fit
from opeb_cli.posterior_fit import FitSettings

Layers = list[tuple[torch.Tensor, torch.Tensor]]


def fit_posterior(
    train: tuple[np.ndarray, np.ndarray],
    valid: tuple[np.ndarray, np.ndarray],
    seed: int,
    settings: FitSettings,
    image_shape: tuple[int, int, int] | None = None,
    progress: posterior_fit.FitProgress | None = None,
) -> posterior_fit.FittedPosterior:
    """AdamW on ``-log q(u | x)`` from ``train`` ``(x, u)``; keep the best on ``valid``."""
    runtime.configure_threads()
    return posterior_fit.fit(
        TorchPosteriorTrainer, train, valid, seed, settings, image_shape, progress
    )


class TorchPosteriorTrainer:
    """Leaf tensors with gradients and a fused AdamW over them."""

    def __init__(
        self,
        params: dict[str, posterior_fit.Layers],
        train: tuple[np.ndarray, np.ndarray],
        valid: tuple[np.ndarray, np.ndarray],
        image_shape: tuple[int, int, int] | None,
        settings: FitSettings,
    ) -> None:
        self._image_shape = image_shape
        self._encoder = settings.encoder
        self._activation = settings.activation
        self._head = settings.head
        self._params = {
            name: [(_tensor(w).requires_grad_(True), _tensor(b).requires_grad_(True))
                   for w, b in layers]
            for name, layers in params.items()
        }
        leaves = [tensor for layers in self._params.values() for pair in layers for tensor in pair]
        self._leaves = leaves
        # the weights' average (settings.ema), from the initial weights; None without one
        self._average = self.snapshot_weights() if settings.ema > 0.0 else None
        self._average_leaves = (
            [t for layers in self._average.values() for pair in layers for t in pair]
            if self._average is not None else []
        )
        # AdamW decays by the step's own rate, as the JAX fit does: p - rate (direction + wd p)
        self._optimizer = torch.optim.AdamW(
            leaves, lr=settings.learning_rate, weight_decay=settings.weight_decay, fused=True
        )
        self._train = (_tensor(train[0]), _tensor(train[1]))
        self._valid = (_tensor(valid[0]), _tensor(valid[1]))

    def run(
        self, indices: np.ndarray, rates: np.ndarray, decays: np.ndarray, truncation: np.ndarray
    ) -> None:
        x, u = self._train
        group = self._optimizer.param_groups[0]
        for index, rate, decay, weight in zip(
            torch.from_numpy(np.ascontiguousarray(indices, dtype=np.int64)), rates.tolist(),
            decays.astype(np.float32).tolist(), truncation.astype(np.float32).tolist(),
        ):
            group["lr"] = rate
            log_q = _log_prob(self._params, x[index], u[index], self._image_shape, self._encoder,
                              self._activation, self._head, weight)
            loss = -torch.mean(log_q)
            self._optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._optimizer.step()
            if self._average is not None:  # average + (1 - decay) (weights - average)
                with torch.no_grad():
                    torch._foreach_lerp_(self._average_leaves, self._leaves, 1.0 - decay)

    def validation_score(self) -> float:
        return float(torch.mean(self._scored(self._current(), *self._valid)))

    def _scored(
        self, params: dict[str, Layers], x: torch.Tensor, u: torch.Tensor, summed: bool = True
    ) -> torch.Tensor:
        """``log q(u | x)`` without gradients (``summed=False``: per coordinate): the images
        encoded block by block (:meth:`_encoded`), then the head alone."""
        with torch.no_grad():
            return _log_prob(params, self._encoded(params, x), u, None, self._encoder,
                             self._activation, self._head, summed=summed)

    def _encoded(self, params: dict[str, Layers], x: torch.Tensor) -> torch.Tensor:
        """The head's input: flat observations as they are; images through the encoder,
        :data:`posterior_fit.ENCODE_BLOCK` at a time (faster per image than one large batch:
        each block's maps stay in the CPU's cache)."""
        if self._image_shape is None:
            return x
        blocks = [
            core.posterior_features(
                params, block, self._image_shape, self._encoder, detach=torch.Tensor.detach
            )
            for block in torch.split(x, posterior_fit.ENCODE_BLOCK)
        ]
        return torch.cat(blocks)

    def snapshot(self) -> dict[str, Layers]:
        if self._average is None:
            return self.snapshot_weights()
        return {
            name: [(w.clone(), b.clone()) for w, b in layers]
            for name, layers in self._average.items()
        }

    def snapshot_weights(self) -> dict[str, Layers]:
        """A copy of the weights themselves (not their average)."""
        return {
            name: [(w.detach().clone(), b.detach().clone()) for w, b in layers]
            for name, layers in self._params.items()
        }

    def _current(self) -> dict[str, Layers]:
        return self._params if self._average is None else self._average

    def log_prob(self, params: dict[str, Layers], x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._scored(params, _tensor(x), _tensor(u)).numpy().astype(np.float64)

    def log_prob_terms(
        self, params: dict[str, Layers], x: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        terms = self._scored(params, _tensor(x), _tensor(u), summed=False)
        return terms.numpy().astype(np.float64)

    def features(self, params: dict[str, Layers], x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self._encoded(params, _tensor(x)).numpy().astype(np.float32)

    def head_layers(self, params: dict[str, Layers]) -> posterior_fit.Layers:
        return [(w.detach().numpy().copy(), b.detach().numpy().copy()) for w, b in params["head"]]


def _log_prob(
    params: dict[str, Layers],
    x: torch.Tensor,
    u: torch.Tensor,
    image_shape: tuple[int, int, int] | None,
    encoder: str,
    activation: str = "relu",
    head: str = "gaussian",
    truncation: float = 1.0,
    summed: bool = True,
) -> torch.Tensor:
    """Per-sample ``log q(u | x)`` of the posterior network (``summed=False``: per skill
    coordinate); with the truncated head, the box's
    log mass enters with the weight ``truncation`` (0: the Gaussian's, as the first steps
    descend)."""
    x = core.posterior_features(params, x, image_shape, encoder, detach=torch.Tensor.detach)
    mean, log_std = core.gaussian_head(_mlp(params["head"], x, activation))
    return core.posterior_log_prob(
        u, mean, log_std, head, posterior_fit.SKILL_HALF_WIDTH, torch.special.log_ndtr,
        truncation, summed,
    )


def _mlp(layers: Layers, x: torch.Tensor, activation: str = "relu") -> torch.Tensor:
    """The MLP of :func:`backends.core.mlp_apply` (ReLU or SiLU), with torch's fused ``addmm``."""
    act = torch.relu if activation == "relu" else torch.nn.functional.silu
    h = x
    for index, (weight, bias) in enumerate(layers):
        h = torch.addmm(bias, h, weight)
        if index < len(layers) - 1:
            h = act(h)
    return h
