"""The random inputs of one update, drawn up front with a ``torch.Generator``.

An update is a deterministic function of the learner state and these draws, so a test can hand
the torch update exactly the skills, latent noise and replay batches the JAX update drew from its
key (``tests/test_parity.py``). Each draw is a dict of tensors whose leading axes index the steps
(and, for the per-parameter copies, the copies):

- a reward-function step: ``u`` (normalised skills ``z / l`` in ``[-0.5, 0.5)``, ``[batch, d]``),
  ``latent_noise`` (``[batch, latent]``), ``replay`` (indices of the Eq.-7 replay batch),
  ``kl_noise`` (the one-sample KL's noise), ``kl_replay`` (``[members, batch]`` indices, one batch
  per KL critic) and ``kl_critic_noise`` (``[members, batch, latent]``);
- a skillset step: ``u`` and ``latent_noise``;
- a parameter-specific copy's step: a reward-function step plus ``eps`` (``[candidates]``, the
  normalised perturbations of its antithetic candidate pairs).

Every draw is made on the generator's device (the CPU); the learner moves them to its own.
"""

from __future__ import annotations

import torch

from backends.torch.replay import Replay

Draws = dict[str, torch.Tensor]


def reward_steps(
    generator: torch.Generator,
    replay: Replay,
    lead: tuple[int, ...],
    batch: int,
    skill_dim: int,
    latent_dim: int,
    members: int,
    recent: int,
    recent_fraction: float,
) -> Draws:
    """The draws of reward-function steps with leading axes ``lead``."""

    def indices(shape: tuple[int, ...]) -> torch.Tensor:
        return replay.sample_indices(generator, shape, recent, recent_fraction)

    host = generator.device
    return {
        "u": torch.rand(*lead, batch, skill_dim, generator=generator, device=host) - 0.5,
        "latent_noise": torch.randn(*lead, batch, latent_dim, generator=generator, device=host),
        "replay": indices((*lead, batch)),
        "kl_noise": torch.randn(*lead, batch, latent_dim, generator=generator, device=host),
        "kl_replay": indices((*lead, members, batch)),
        "kl_critic_noise": torch.randn(
            *lead, members, batch, latent_dim, generator=generator, device=host
        ),
    }


def skillset_steps(
    generator: torch.Generator, lead: tuple[int, ...], batch: int, skill_dim: int, latent_dim: int
) -> Draws:
    """The draws of skillset steps (or of one reward evaluation) with leading axes ``lead``."""
    host = generator.device
    return {
        "u": torch.rand(*lead, batch, skill_dim, generator=generator, device=host) - 0.5,
        "latent_noise": torch.randn(*lead, batch, latent_dim, generator=generator, device=host),
    }


def copy_steps(
    generator: torch.Generator,
    replay: Replay,
    lead: tuple[int, ...],
    candidates: int,
    batch: int,
    skill_dim: int,
    latent_dim: int,
    members: int,
    recent: int,
    recent_fraction: float,
) -> Draws:
    """The draws of the parameter-specific copies' steps (``lead`` ends with the copies axis)."""
    draws = reward_steps(
        generator, replay, lead, batch, skill_dim, latent_dim, members, recent, recent_fraction
    )
    draws["eps"] = torch.randn(*lead, candidates, generator=generator, device=generator.device)
    return draws


def at(draws: Draws, index: int) -> Draws:
    """The draws of step ``index`` (the first leading axis)."""
    return {name: value[index] for name, value in draws.items()}
