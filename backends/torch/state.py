"""The torch learner's state and its crossing to the checkpoint's flat named arrays.

``State`` holds the skillset (``theta``: the policy's flat parameters, ``log_side``: log of the
skill cube's side ``l``), the shared reward networks, the replay buffer and the standardisation
of ``s_n``. :meth:`State.to_arrays` writes the layout of ``run.ckpt`` (the same names and shapes
as the JAX backend), and :meth:`State.from_arrays` reads it back, whichever backend wrote it.
A fresh state is drawn on the CPU with the run's generator and then moved to the learner's
device (:meth:`State.to`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from backends import policy_init
from backends.torch import networks
from backends.torch.networks import Layers, from_numpy, to_numpy
from backends.torch.replay import Replay
from environments import Environment
from opeb_cli.config import (
    Config,
    abstraction_encoder_sizes,
    abstraction_keypoint_sizes,
    policy_sizes_of,
    policy_start_input,
)


@dataclass
class State:
    """Everything an update reads and changes, apart from the optimisers' states (plain tensors:
    the steps are functional, ``torch.func`` takes the gradients)."""

    theta: torch.Tensor
    log_side: torch.Tensor
    nets: dict[str, Layers]
    replay: Replay
    obs_stats: tuple[torch.Tensor, torch.Tensor]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The checkpoint's named arrays."""
        return {
            "policy.theta": to_numpy(self.theta),
            "skill_side.log_side": to_numpy(self.log_side),
            "reward.obs_mean": to_numpy(self.obs_stats[0]),
            "reward.obs_std": to_numpy(self.obs_stats[1]),
            **networks.nets_to_arrays(self.nets),
            **self.replay.to_arrays(),
        }

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], device: torch.device | str = "cpu"
    ) -> State:
        """A state on ``device`` from the checkpoint's named arrays (written by either backend)."""

        def tensor(name: str) -> torch.Tensor:
            return from_numpy(arrays[name], device)

        return cls(
            theta=tensor("policy.theta"),
            log_side=tensor("skill_side.log_side").reshape(()),
            nets=networks.nets_from_arrays(arrays, device),
            replay=Replay.from_arrays(arrays, device),
            obs_stats=(tensor("reward.obs_mean"), tensor("reward.obs_std")),
        )

    @property
    def device(self) -> torch.device:
        return self.theta.device

    def to(self, device: torch.device) -> State:
        """The same state on ``device``."""
        return State(
            theta=self.theta.to(device),
            log_side=self.log_side.to(device),
            nets=networks.nets_to(self.nets, device),
            replay=self.replay.to(device),
            obs_stats=(self.obs_stats[0].to(device), self.obs_stats[1].to(device)),
        )


def initial_state(config: Config, env: Environment, generator: torch.Generator) -> State:
    """A fresh state on the generator's device (the CPU): a small random policy, fresh reward
    networks, an empty replay buffer."""
    layers = networks.init_mlp(generator, policy_sizes_of(config, env), config.policy.init_scale)
    theta = torch.cat([torch.cat([w.reshape(-1), b]) for w, b in layers])
    if config.policy.centre_outputs:
        theta = from_numpy(
            policy_init.centred_policy(
                to_numpy(theta),
                policy_sizes_of(config, env),
                np.asarray(policy_start_input(env), np.float32),
                config.skill_side.initial,
                config.policy.activation,
            ),
            theta.device,
        )
    nets = networks.init_reward_networks(
        generator,
        env.action_dim,
        env.obs_dim,
        env.skill_dim,
        config.reward.latent_dim,
        config.reward.hidden,
        config.reward.kl_critics,
        abstraction_encoder_sizes(env),
        abstraction_keypoint_sizes(env, config),
    )
    host = generator.device
    return State(
        theta=theta,
        log_side=torch.tensor(float(np.log(config.skill_side.initial)), device=host),
        nets=nets,
        replay=Replay.empty(
            config.interaction.replay_capacity, env.obs_dim, env.action_dim, host
        ),
        obs_stats=(torch.zeros(env.obs_dim, device=host), torch.ones(env.obs_dim, device=host)),
    )
