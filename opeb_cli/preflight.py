"""Before a run folder is made: will this config fit in memory at all?

A config can pass validation field by field (every width, batch and count within its own
bound) and still ask for more memory than any machine has: ``policy.batch`` 16 million skills
through a 16,384-wide layer is a petabyte. Without this check such a run makes its folder,
compiles, and dies in ``RESOURCE_EXHAUSTED`` (or the kernel's OOM killer) with a traceback.

:func:`estimate` adds up, for the largest arrays an update builds, a generous estimate of their
bytes (float32, an activation and its gradient per layer, Adam's two moments per parameter);
:func:`check_fits` refuses, with one line naming the largest term, a config whose estimate
exceeds the machine's physical memory. The estimate is an upper bound of the order of magnitude,
not a prediction: the shipped presets estimate under 1 GiB (a test keeps it so), and what it
refuses is out of reach by orders of magnitude.
"""

from __future__ import annotations

import os
from typing import Any

from backends.core import count_parameters
from opeb_cli.config import Config, policy_sizes_of
from opeb_cli.resolve import ConfigError

FLOAT = 4  # bytes of a float32
ACTIVATION_COPIES = 3  # an activation, its gradient, and one temporary
PARAMETER_COPIES = 4  # a parameter, its gradient, Adam's two moments
NETWORKS = 4  # latent model, abstraction, posterior, one KL critic: each of reward.hidden


def estimate(config: Config, env: Any) -> dict[str, int]:
    """Bytes of the largest parts of one update, by the config keys that size them."""
    obs, action, skill = env.obs_dim, env.action_dim, env.skill_dim
    policy_sizes = policy_sizes_of(config, env)
    policy_width = sum(policy_sizes)
    reward_width = max(obs, action, 1) + sum(config.reward.hidden) + 2 * max(skill, 1)
    reward_parameters = count_parameters(
        [max(obs, action) + 1, *config.reward.hidden, 2 * max(skill, config.reward.latent_dim)]
    )
    reward_batch = config.reward.batch
    parts = {
        "interaction.replay_capacity (the replay buffer)": config.interaction.replay_capacity
        * (2 * obs + action)
        * FLOAT,
        "interaction.skills_per_phase (a phase's rollouts)": config.interaction.skills_per_phase
        * (env.n_steps * action + 2 * obs)
        * FLOAT
        * ACTIVATION_COPIES,
        "policy.batch x policy.hidden (the skillset step)": config.policy.batch
        * policy_width
        * FLOAT
        * ACTIVATION_COPIES,
        "reward.batch x reward.hidden (the reward networks)": reward_batch
        * reward_width
        * NETWORKS
        * FLOAT
        * ACTIVATION_COPIES,
        "reward.kl_critics x reward.batch (the KL-critic ensemble)": config.reward.kl_critics
        * (reward_batch * reward_width * ACTIVATION_COPIES + reward_parameters * PARAMETER_COPIES)
        * FLOAT,
        "logging.quick_eval_samples (a quick check)": config.logging.quick_eval_samples
        * (obs + skill + action * env.n_steps)
        * FLOAT
        * ACTIVATION_COPIES,
    }
    if config.algo == "opeb" and config.estimator == "per-parameter":
        copies = count_parameters(policy_sizes) + 1
        per_copy = (
            2
            * config.per_parameter.candidates
            * config.per_parameter.batch
            * reward_width
            * NETWORKS
            * ACTIVATION_COPIES
            + NETWORKS * reward_parameters * PARAMETER_COPIES
        )
        parts["per_parameter.* x |theta| (the parameter-specific copies)"] = (
            copies * per_copy * FLOAT
        )
    if config.algo == "opeb" and config.estimator == "paper":
        candidates = 4 if config.skill_side.learn else 2
        per_copy = (
            candidates
            * config.paper.candidates
            * config.paper.batch
            * reward_width
            * NETWORKS
            * ACTIVATION_COPIES
            + NETWORKS * reward_parameters * PARAMETER_COPIES
        )
        parts["paper.* x |theta| (the persistent parameter-specific copies)"] = (
            count_parameters(policy_sizes) * per_copy * FLOAT
        )
    return parts


def network_scalars(config: Config, env: Any) -> int:
    """An upper bound on the scalars of every network a run holds (policy, reward networks,
    KL critics, a baseline's posterior or VAE), image encoders included."""
    widest_input = max(env.obs_dim, env.action_dim) + 1
    widest_output = 2 * max(env.skill_dim, config.reward.latent_dim)
    reward = count_parameters([widest_input, *config.reward.hidden, widest_output])
    baselines = sum(  # a VAE decodes the observation itself
        count_parameters([widest_input, *hidden, 2 * max(widest_output, env.obs_dim)])
        for hidden in (
            config.vic.posterior_hidden,
            config.gcrl.vae_hidden,
            config.eb.posterior_hidden,
        )
    )
    policy = count_parameters(policy_sizes_of(config, env))
    return policy + (NETWORKS + config.reward.kl_critics) * reward + 2 * baselines


def physical_memory() -> int | None:
    """This machine's physical memory in bytes, or ``None`` where it cannot be read."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def check_fits(config: Config, env: Any, memory: int | None = None) -> None:
    """Raise :class:`ConfigError` if ``config`` cannot fit in ``memory`` (default: all of it)."""
    memory = physical_memory() if memory is None else memory
    if memory is None:
        return
    parts = estimate(config, env)
    total = sum(parts.values())
    if total <= memory:
        return
    largest = max(parts, key=parts.__getitem__)
    raise ConfigError(
        f"this config needs about {_gib(total)} of memory for one update, more than this "
        f"machine's {_gib(memory)}; the largest part is {largest}: {_gib(parts[largest])}"
    )


def _gib(size: int) -> str:
    return f"{size / 2**30:,.1f} GiB"
