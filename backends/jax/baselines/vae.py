"""The VAE of RIG (Nair et al. 2018): a latent goal space learned from observed images.

The encoder reads a standardised image through the same pointwise convolutional encoder and
spatial soft-argmax as the rest of opeb (:func:`backends.core.pixel_encoder_apply`), then an MLP
gives a diagonal Gaussian over the latent (the skill's dimension ``d``). The decoder, an MLP from
the latent, gives the mean of a unit-variance Gaussian over the standardised image. The loss is
the negative evidence lower bound with the KL to ``N(0, I)`` weighted by ``gcrl.vae_beta``; the
goal of an observation is its encoder mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from backends import core
from backends.jax import networks


@dataclass(frozen=True)
class Vae:
    """Shapes and settings of the VAE; its parameters are a dict pytree."""

    obs_dim: int
    latent_dim: int
    hidden: tuple[int, ...]
    encoder_sizes: tuple[int, ...]
    image_shape: tuple[int, int, int]
    activation: str
    beta: float

    def init(self, key: jax.Array) -> dict:
        k_pix, k_enc, k_dec = jax.random.split(key, 3)
        features = 2 * self.encoder_sizes[-1]
        return {
            "pixels": networks.init_mlp(k_pix, list(self.encoder_sizes)),
            "encoder": networks.init_mlp(k_enc, [features, *self.hidden, 2 * self.latent_dim], 0.5),
            "decoder": networks.init_mlp(k_dec, [self.latent_dim, *self.hidden, self.obs_dim]),
        }

    def encode(self, params: dict, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Mean and log std of the latent of standardised images ``x``."""
        features = core.pixel_encoder_apply(
            params["pixels"], x, self.image_shape, detach=jax.lax.stop_gradient
        )
        return core.gaussian_head(core.mlp_apply(params["encoder"], features, self.activation))

    def loss(self, params: dict, x: jax.Array, noise: jax.Array) -> tuple[jax.Array, dict]:
        """The negative ELBO per image, averaged, and its two terms."""
        mean, log_std = self.encode(params, x)
        latent = mean + jnp.exp(log_std) * noise
        reconstruction = core.mlp_apply(params["decoder"], latent, self.activation)
        nll = 0.5 * jnp.mean(jnp.sum((x - reconstruction) ** 2, axis=-1))
        zeros = jnp.zeros_like(mean)
        kl = jnp.mean(core.gaussian_kl(mean, log_std, zeros, zeros))
        return nll + self.beta * kl, {"vae_reconstruction": nll, "vae_kl": kl}
