"""Dense networks for the torch backend: lists of ``(W, b)`` tensors, their init and forward.

A weight is ``[..., in, out]`` and a bias ``[..., out]``; leading axes stack ensemble members
(the KL critics) or parameter-specific copies, and the forward is a batched matmul over them. The
layout is the one of the JAX backend and of ``run.ckpt`` (``reward.<net>.<i>.weight`` / ``.bias``),
so a network moves between backends as named arrays. Every reward network takes, after its own
input, ``CANDIDATE_FEATURES`` extra inputs describing the candidate skillset it scores; their
first-layer rows start at zero, so a parameter-specific copy starts as an exact copy.

Weights are drawn on the CPU with the run's generator (so every device starts from the same
numbers) and moved to the learner's device; checkpoint arrays are read onto a given device.

The forward is written with torch's fused ops (``addmm``/``baddbmm``, ``F.elu``) rather than
:func:`backends.core.mlp_apply`: the same math, but the core's ELU is four elementwise ops, which
measured about 2.5x slower per activation in eager torch on this machine.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from backends.core import layer_shapes
from opeb_cli.skillset import mlp_from_arrays, mlp_to_arrays

CANDIDATE_FEATURES = 1
ENCODER = "abstraction_encoder"  # the abstraction's pointwise image encoder, on image tasks
KEYPOINTS = "abstraction_keypoints"  # a 3x3 keypoint encoder beside it (reward.*)
ENCODERS = (ENCODER, KEYPOINTS)  # what the parameter-specific copies share rather than own
NETS = ("latent_model", "abstraction", "posterior", "kl_critic")

Layers = list[tuple[torch.Tensor, torch.Tensor]]

_ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu, "elu": F.elu}


def dense(layers: Layers, x: torch.Tensor, activation: str) -> torch.Tensor:
    """``x @ W + b`` layer by layer, ``activation`` between layers, linear output.

    ``x`` is ``[..., rows, in]``; weights broadcast against its leading axes.
    """
    act = _ACTIVATIONS[activation]
    h = x
    last = len(layers) - 1
    for index, (weight, bias) in enumerate(layers):
        if h.dim() == 2 and weight.dim() == 2:
            h = torch.addmm(bias, h, weight)
        elif h.dim() == 3 and weight.dim() == 3 and h.shape[0] == weight.shape[0]:
            h = torch.baddbmm(bias.unsqueeze(-2), h, weight)
        else:
            h = torch.matmul(h, weight) + bias.unsqueeze(-2)
        if index < last:
            h = act(h)
    return h


def init_mlp(generator: torch.Generator, sizes: list[int], out_scale: float = 1.0) -> Layers:
    """LeCun-normal weights, zero biases; the output layer scaled by ``out_scale``."""
    shapes = layer_shapes(sizes)
    layers = []
    for index, (w_shape, b_shape) in enumerate(shapes):
        scale = 1.0 / math.sqrt(w_shape[0])
        if index == len(shapes) - 1:
            scale *= out_scale
        weight = scale * torch.randn(w_shape, generator=generator, device=generator.device)
        layers.append((weight, torch.zeros(b_shape, device=generator.device)))
    return layers


def init_reward_networks(
    generator: torch.Generator,
    action_dim: int,
    obs_dim: int,
    skill_dim: int,
    latent_dim: int,
    hidden: list[int],
    kl_critics: int,
    encoder_sizes: list[int] | None = None,
    keypoint_sizes: list[int] | None = None,
) -> dict[str, Layers]:
    """The four reward networks: latent model, abstraction, posterior, KL-critic ensemble.

    With ``encoder_sizes`` (image observations) the abstraction reads ``s_n`` through the
    pointwise image encoder ``abstraction_encoder`` of those widths, whose soft-argmax
    coordinates (twice its last width) replace the observation as the abstraction's input.
    With ``keypoint_sizes`` as well, a keypoint encoder ``abstraction_keypoints`` of those widths
    (:func:`init_keypoint_encoder`, drawn last) adds its keypoints and peaks (three times its
    last width).
    """
    c = CANDIDATE_FEATURES
    nets = {}
    if encoder_sizes:
        nets[ENCODER] = init_mlp(generator, list(encoder_sizes))
        obs_dim = 2 * encoder_sizes[-1]
        if keypoint_sizes:
            nets[KEYPOINTS] = []  # drawn last, so the other networks' draws do not move
            obs_dim += 3 * keypoint_sizes[-1]
    nets |= {
        "latent_model": init_mlp(generator, [action_dim + c, *hidden, 2 * latent_dim], 0.5),
        "abstraction": init_mlp(generator, [obs_dim + c, *hidden, 2 * latent_dim], 0.5),
        "posterior": init_mlp(generator, [latent_dim + c, *hidden, 2 * skill_dim], 0.5),
    }
    members = [init_mlp(generator, [action_dim + c, *hidden, 1], 0.1) for _ in range(kl_critics)]
    nets["kl_critic"] = [
        (torch.stack([m[i][0] for m in members]), torch.stack([m[i][1] for m in members]))
        for i in range(len(members[0]))
    ]
    for name in NETS:
        nets[name][0][0][..., -c:, :] = 0.0
    if KEYPOINTS in nets:
        nets[KEYPOINTS] = init_keypoint_encoder(generator, list(keypoint_sizes))
    return nets


def init_keypoint_encoder(generator: torch.Generator, sizes: list[int]) -> Layers:
    """A 3x3 convolution ``[3, 3, in, out]`` then 1x1 ones ``[in, out]``, LeCun-normal over each
    layer's fan-in, zero biases (the layout of :func:`backends.core.keypoint_encoder_apply`)."""
    layers = []
    for index, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        shape = (3, 3, fan_in, fan_out) if index == 0 else (fan_in, fan_out)
        taps = 9 if index == 0 else 1
        weight = torch.randn(shape, generator=generator, device=generator.device)
        layers.append(
            (weight / math.sqrt(taps * fan_in), torch.zeros(fan_out, device=generator.device))
        )
    return layers


def trainable_names(nets: dict[str, Layers]) -> tuple[str, ...]:
    """The networks Eq. 7 trains: all but the KL critics (the image encoder included)."""
    return tuple(name for name in nets if name != "kl_critic")


def flatten(nets: dict[str, Layers], names: tuple[str, ...]) -> list[torch.Tensor]:
    """The tensors of networks ``names`` as one list (``W0, b0, W1, ...`` per network)."""
    return [tensor for name in names for layer in nets[name] for tensor in layer]


def unflatten(flat: list[torch.Tensor], depths: dict[str, int]) -> dict[str, Layers]:
    """The inverse of :func:`flatten`, for networks of ``depths`` layers, in that order."""
    nets, start = {}, 0
    for name, depth in depths.items():
        nets[name] = [(flat[start + 2 * i], flat[start + 2 * i + 1]) for i in range(depth)]
        start += 2 * depth
    return nets


def depths(nets: dict[str, Layers], names: tuple[str, ...]) -> dict[str, int]:
    """The layer counts of networks ``names``: the layout :func:`unflatten` needs."""
    return {name: len(nets[name]) for name in names}


def stack_copies(tensors: list[torch.Tensor], copies: int) -> list[torch.Tensor]:
    """``copies`` independent, contiguous copies of ``tensors`` along a new leading axis."""
    return [t.unsqueeze(0).expand(copies, *t.shape).clone() for t in tensors]


def nets_to_arrays(nets: dict[str, Layers]) -> dict[str, np.ndarray]:
    """The networks as the checkpoint's named arrays ``reward.<net>.<i>.weight`` / ``.bias``."""
    arrays: dict[str, np.ndarray] = {}
    for name, layers in nets.items():
        host = [(to_numpy(w), to_numpy(b)) for w, b in layers]
        arrays.update(mlp_to_arrays(host, f"reward.{name}"))
    return arrays


def nets_from_arrays(
    arrays: dict[str, np.ndarray], device: torch.device | str = "cpu"
) -> dict[str, Layers]:
    """The inverse of :func:`nets_to_arrays`, as float32 tensors on ``device``."""
    names = tuple(name for name in ENCODERS if f"reward.{name}.0.weight" in arrays) + NETS
    return {
        name: [
            (from_numpy(w, device), from_numpy(b, device))
            for w, b in mlp_from_arrays(arrays, f"reward.{name}")
        ]
        for name in names
    }


def nets_to(nets: dict[str, Layers], device: torch.device) -> dict[str, Layers]:
    """The networks moved to ``device``."""
    return {
        name: [(w.to(device), b.to(device)) for w, b in layers] for name, layers in nets.items()
    }


def from_numpy(array: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """A float32 tensor on ``device`` holding a copy of ``array``."""
    return torch.tensor(np.asarray(array, dtype=np.float32), device=device)


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A host copy of ``tensor`` (from any device), for a checkpoint."""
    return tensor.detach().cpu().numpy().copy()
