"""The posterior ``q(z | s_n)`` that VIC and EB fit to on-policy rollouts, in the checkpoint layout.

It is built from the two halves :class:`opeb_cli.skillset.Skillset` already decodes with, so
``opeb viz entropies`` draws a baseline's skills decoded back from ``s_n`` unchanged: the
abstraction (``reward.abstraction``: standardised ``s_n``, through the pointwise image encoder
``reward.abstraction_encoder`` on image tasks, to a Gaussian latent of bounded mean and floored
log std) and the posterior (``reward.posterior``: that latent to a Gaussian over the unit skill
``u = z / l``). The latent has the skill's dimension ``d`` (at least ``reward.latent_dim``), and
training draws it by reparameterisation; the rewards use its mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

from backends import core
from backends.jax import networks
from environments import Environment
from opeb_cli.config import Config, abstraction_encoder_sizes


@dataclass(frozen=True)
class StatePosterior:
    """Shapes and settings of one ``q(z | s_n)``; its parameters are a dict pytree."""

    obs_dim: int
    skill_dim: int
    latent_dim: int
    hidden: tuple[int, ...]
    encoder_sizes: tuple[int, ...]
    image_shape: tuple[int, int, int] | None
    activation: str
    min_log_std: float

    @classmethod
    def of(cls, config: Config, env: Environment, hidden: list[int]) -> StatePosterior:
        return cls(
            obs_dim=env.obs_dim,
            skill_dim=env.skill_dim,
            latent_dim=max(env.skill_dim, config.reward.latent_dim),
            hidden=tuple(hidden),
            encoder_sizes=tuple(abstraction_encoder_sizes(env)),
            image_shape=env.image_shape,
            activation=config.reward.activation,
            min_log_std=config.reward.latent_min_log_std,
        )

    def init(self, key: jax.Array) -> dict:
        k_enc, k_abs, k_post = jax.random.split(key, 3)
        nets = {}
        features = self.obs_dim
        if self.encoder_sizes:
            nets["abstraction_encoder"] = networks.init_mlp(k_enc, list(self.encoder_sizes))
            features = 2 * self.encoder_sizes[-1]
        nets["abstraction"] = networks.init_mlp(
            k_abs, [features, *self.hidden, 2 * self.latent_dim], 0.5
        )
        nets["posterior"] = networks.init_mlp(
            k_post, [self.latent_dim, *self.hidden, 2 * self.skill_dim], 0.5
        )
        return nets

    def latent(self, nets: dict, s_n: jax.Array, obs_stats: tuple) -> tuple[jax.Array, jax.Array]:
        """Mean and log std of the latent of observations ``s_n``."""
        mean, std = obs_stats
        x = (s_n - mean) / std
        if "abstraction_encoder" in nets:
            x = core.pixel_encoder_apply(
                nets["abstraction_encoder"], x, self.image_shape, detach=jax.lax.stop_gradient
            )
        out = core.mlp_apply(nets["abstraction"], x, self.activation)
        return core.latent_head(out, self.min_log_std)

    def log_prob(
        self, nets: dict, s_n: jax.Array, u: jax.Array, obs_stats: tuple, noise: jax.Array | None
    ) -> jax.Array:
        """``log q(u | s_n)`` per sample (unit skills); ``noise`` draws the latent (None: mean)."""
        mean, log_std = self.latent(nets, s_n, obs_stats)
        z_n = mean if noise is None else mean + jnp.exp(log_std) * noise
        out = core.mlp_apply(nets["posterior"], z_n, self.activation)
        q_mean, q_log_std = core.gaussian_head(out)
        return core.gaussian_log_prob(u, q_mean, q_log_std)

    def fit(
        self,
        optimiser: optax.GradientTransformation,
        nets: dict,
        opt_state,
        s_n: jax.Array,
        u: jax.Array,
        obs_stats: tuple,
        key: jax.Array,
        steps: int,
    ):
        """``steps`` full-batch Adam steps of maximum likelihood on ``(u, s_n)``; the mean loss."""

        def one(carry, step_key):
            params, state = carry
            noise = jax.random.normal(step_key, (s_n.shape[0], self.latent_dim))
            loss, grads = jax.value_and_grad(
                lambda p: -jnp.mean(self.log_prob(p, s_n, u, obs_stats, noise))
            )(params)
            updates, state = optimiser.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), loss

        (nets, opt_state), losses = jax.lax.scan(
            one, (nets, opt_state), jax.random.split(key, steps)
        )
        return nets, opt_state, jnp.mean(losses)
