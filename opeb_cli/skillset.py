"""A trained skillset read back from a checkpoint, run with NumPy: the policy and its decoders.

Everything outside training (evaluation, figures) goes through this class, so it needs neither
JAX nor torch. Array names follow the checkpoint layout written by the backends:

- ``policy.theta`` (flat ``theta``) and ``skill_side.log_side`` (``log l``);
- ``reward.obs_mean`` / ``reward.obs_std``: the standardisation of ``s_n`` for the abstraction;
- ``reward.<net>.<i>.weight`` / ``.bias`` for ``latent_model`` (``p_eta``, input: action scaled to
  [-1, 1]), ``abstraction`` (``p_alpha``, input: standardised ``s_n``) and ``posterior``
  (``q_phi``, input: ``z_n``, output: the normalised skill ``u = z / l``); each ends in a
  Gaussian head (mean, log std). A first layer with more input rows than the input takes the
  shared networks' candidate features, which are zero outside the per-parameter copies.

A baseline's checkpoint (``--algo eb|vic|gcrl``) may lack some of these networks; decoding
through a missing one gives NaN skills, which the figures leave out.
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from backends import core
from environments import (
    Environment,
    EnvironmentSpecError,
    UnknownEnvironmentError,
    get_environment,
    names,
)
from opeb_cli.checkpoint import Checkpoint, CheckpointError
from opeb_cli.config import Config, policy_sizes_of, policy_start_input


def mlp_from_arrays(
    arrays: dict[str, np.ndarray], prefix: str
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W, b)`` layers stored under ``prefix.<i>.weight`` / ``prefix.<i>.bias``."""
    layers = []
    index = 0
    while f"{prefix}.{index}.weight" in arrays:
        layers.append((arrays[f"{prefix}.{index}.weight"], arrays[f"{prefix}.{index}.bias"]))
        index += 1
    if not layers:
        raise CheckpointError(f"checkpoint has no network {prefix!r}")
    return layers


def mlp_to_arrays(layers: list[tuple[Any, Any]], prefix: str) -> dict[str, np.ndarray]:
    """The inverse of :func:`mlp_from_arrays`."""
    out = {}
    for index, (weight, bias) in enumerate(layers):
        out[f"{prefix}.{index}.weight"] = np.asarray(weight)
        out[f"{prefix}.{index}.bias"] = np.asarray(bias)
    return out


SIDE_SLACK = 1.001  # float32 rounding of log l at a bound


def checked_side(config: Config, log_side: float) -> float:
    """``l = exp(log_side)`` of a checkpoint, if it lies where training keeps it: within the
    outer actor's clip for OPEB, or a baseline's own fixed cube (GCRL's goal cube); else a
    :class:`CheckpointError` (a huge ``log l`` would make every skill and action non-finite)."""
    sides = [config.skill_side.minimum, config.skill_side.maximum, config.skill_side.initial]
    if config.algo != "opeb":
        sides += [config.gcrl.goal_side, 1.0, 2.0]
    low, high = min(sides) / SIDE_SLACK, max(sides) * SIDE_SLACK
    if not math.log(low) <= log_side <= math.log(high):  # False for NaN too
        raise CheckpointError(
            f"checkpoint's skill side l = exp({log_side:.4g}) lies outside [{low:g}, {high:g}], "
            "where training keeps it"
        )
    return math.exp(log_side)


@dataclass
class Skillset:
    """The frozen skillset ``(l, theta)`` of a checkpoint plus its training reward functions."""

    env: Environment
    config: Config
    theta: np.ndarray
    side: float
    arrays: dict[str, np.ndarray]

    @classmethod
    def from_checkpoint(cls, checkpoint: Checkpoint) -> Skillset:
        config = Config.model_validate(checkpoint.config)
        try:
            env = get_environment(config.env)
        except EnvironmentSpecError as error:  # refused (not trusted), or failed to build
            raise CheckpointError(f"the checkpoint's {error}") from None
        except UnknownEnvironmentError:
            raise CheckpointError(
                f"checkpoint of environment {reprlib.repr(config.env)}, which this opeb does not "
                "have "
                f"(it has: {', '.join(names())})"
            ) from None
        try:
            theta = checkpoint.arrays["policy.theta"].astype(np.float32)
            log_side = float(checkpoint.arrays["skill_side.log_side"].item())
        except KeyError as missing:
            raise CheckpointError(f"checkpoint lacks the array {missing}") from None
        except (TypeError, ValueError):
            raise CheckpointError(
                "checkpoint's policy.theta or skill_side.log_side is not a numeric array"
            ) from None
        side = checked_side(config, log_side)
        sizes = policy_sizes_of(config, env)
        if theta.shape != (core.count_parameters(sizes),):
            raise CheckpointError(
                f"checkpoint's policy.theta has shape {list(theta.shape)}; a {config.env} policy "
                f"of sizes {sizes} has {core.count_parameters(sizes)} parameters"
            )
        return cls(env=env, config=config, theta=theta, side=side, arrays=checkpoint.arrays)

    @property
    def sizes(self) -> list[int]:
        return policy_sizes_of(self.config, self.env)

    def sample_skills(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` skills uniform on the cube ``[-l/2, l/2]^d``."""
        u = rng.random((n, self.env.skill_dim), dtype=np.float32) - 0.5
        return (u * self.side).astype(np.float32)

    def actions(self, z: np.ndarray) -> np.ndarray:
        """The greedy open-loop actions of skills ``z`` ``[n, d]``."""
        return np.asarray(
            core.policy_actions(
                self.theta,
                self.sizes,
                np.asarray(policy_start_input(self.env), dtype=np.float32),
                np.asarray(z, dtype=np.float32),
                self.env.action_low,
                self.env.action_high,
                self.config.policy.activation,
            ),
            dtype=np.float32,
        )

    def _sample_gaussian(
        self, prefix: str, x: np.ndarray, rng: np.random.Generator, latent: bool = False
    ) -> np.ndarray:
        layers = mlp_from_arrays(self.arrays, prefix)
        extra = layers[0][0].shape[0] - x.shape[-1]
        if extra > 0:
            x = np.concatenate([x, np.zeros((*x.shape[:-1], extra), x.dtype)], axis=-1)
        out = core.mlp_apply(layers, x, self.config.reward.activation)
        if latent:
            mean, log_std = core.latent_head(out, self.config.reward.latent_min_log_std)
        else:
            mean, log_std = core.gaussian_head(out)
        return mean + np.exp(log_std) * rng.standard_normal(mean.shape).astype(np.float32)

    def has_network(self, name: str) -> bool:
        """Whether the checkpoint holds ``reward.<name>`` (a baseline may lack some decoders)."""
        return f"reward.{name}.0.weight" in self.arrays

    def _undecodable(self, n: int) -> np.ndarray:
        """NaN skills: what a decoder the checkpoint lacks gives (figures draw nothing there)."""
        return np.full((n, self.env.skill_dim), np.nan, dtype=np.float32)

    def _decode(self, z_n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self._sample_gaussian("reward.posterior", z_n, rng) * self.side

    def decode_states(self, s_n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Skills sampled from ``q_phi(z | z_n)``, ``z_n ~ p_alpha(z_n | s_n)``.

        NaN where the checkpoint has no abstraction and posterior (the GCRL baseline).
        """
        if not (self.has_network("abstraction") and self.has_network("posterior")):
            return self._undecodable(len(s_n))
        mean, std = self.arrays["reward.obs_mean"], self.arrays["reward.obs_std"]
        x = (s_n - mean) / std
        if self.env.image_shape is not None:
            encoder = mlp_from_arrays(self.arrays, "reward.abstraction_encoder")
            keypoints = None
            if self.has_network("abstraction_keypoints"):
                keypoints = mlp_from_arrays(self.arrays, "reward.abstraction_keypoints")
            x = core.side_by_side_features(
                encoder, keypoints, x.astype(np.float32), self.env.image_shape
            )
        z_n = self._sample_gaussian("reward.abstraction", x, rng, latent=True)
        return self._decode(z_n, rng)

    def decode_actions(self, a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Skills sampled from ``q_phi(z | z_n)``, ``z_n ~ p_eta(z_n | a)``.

        NaN where the checkpoint has no latent model or posterior (the baselines have none).
        """
        if not (self.has_network("latent_model") and self.has_network("posterior")):
            return self._undecodable(len(a))
        low, high = self.env.action_low, self.env.action_high
        a_scaled = (a - 0.5 * (high + low)) / (0.5 * (high - low))
        z_n = self._sample_gaussian("reward.latent_model", a_scaled, rng, latent=True)
        return self._decode(z_n, rng)
