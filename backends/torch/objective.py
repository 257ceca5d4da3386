"""OPEB's objective in torch: the reward of a skillset and the losses of its reward functions.

The same objective as ``backends/jax/objective.py``, composed from the shared math of
:mod:`backends.core` (Gaussian log-densities and KL, the latent head, ``H(Z | l)``, Eq. 6 and 7)
and the networks of :mod:`backends.torch.networks`. Names: ``nets`` holds the latent model
``p_eta(z_n | a)``, the abstraction ``p_alpha(z_n | s_n)``, the posterior ``q_phi(u | z_n)``
(over the normalised skill ``u = z / l``) and the KL-critic ensemble ``Q_gamma^KL(a)``; ``cand``
is the candidate feature each network gets after its input (zeros for the shared networks, a
copy's normalised parameter perturbation for the per-parameter copies).

Every function works on any leading axes: the shared networks see ``[rows, ...]``, the
per-parameter copies ``[copies, rows, ...]`` with weights ``[copies, in, out]`` (and the same code
runs for one copy under ``torch.func.vmap``). Functions return per-row values; callers average.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from backends import core
from backends.torch import networks
from backends.torch.networks import ENCODER, KEYPOINTS, Layers, dense


@dataclass(frozen=True)
class Problem:
    """The static shape of the task: policy layout, bounds and network settings."""

    policy_sizes: tuple[int, ...]
    policy_activation: str
    reward_activation: str
    skill_dim: int
    s0: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor
    kl_pessimism: float
    kl_estimator: str
    kl_balance: float = 0.5
    latent_min_log_std: float = core.LOG_STD_MIN
    replay_recent: int = 0
    replay_recent_fraction: float = 0.0
    image_shape: tuple[int, int, int] | None = None

    def actions(self, theta: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Greedy open-loop actions of skills ``z`` ``[..., batch, d]`` under ``theta``.

        The math of :func:`backends.core.policy_actions`, for any leading axes of ``theta``
        (one policy per candidate skillset).
        """
        s0 = self.s0.expand(*z.shape[:-1], self.s0.shape[-1])
        out = dense(
            core.unflatten(theta, self.policy_sizes), torch.cat([s0, z], -1), self.policy_activation
        )
        mid = 0.5 * (self.action_high + self.action_low)
        half = 0.5 * (self.action_high - self.action_low)
        return torch.clamp(mid + half * torch.tanh(out), self.action_low, self.action_high)

    def scale_actions(self, a: torch.Tensor) -> torch.Tensor:
        mid = 0.5 * (self.action_high + self.action_low)
        half = 0.5 * (self.action_high - self.action_low)
        return (a - mid) / half


def with_candidate(x: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
    """``x`` with the candidate feature appended (``cand`` broadcasts to ``[..., rows, F]``)."""
    return torch.cat([x, cand.expand(*x.shape[:-1], cand.shape[-1])], -1)


def gaussian(problem: Problem, layers: Layers, x: torch.Tensor, cand: torch.Tensor):
    """Mean and log std of a Gaussian network at inputs ``x`` with candidate feature ``cand``."""
    return core.gaussian_head(dense(layers, with_candidate(x, cand), problem.reward_activation))


def _latent(problem: Problem, layers: Layers, x: torch.Tensor, cand: torch.Tensor):
    out = dense(layers, with_candidate(x, cand), problem.reward_activation)
    return core.latent_head(out, problem.latent_min_log_std)


def latent_of_actions(problem: Problem, nets: dict, a: torch.Tensor, cand: torch.Tensor):
    """``p_eta(z_n | a)``: mean and log std of the latent of actions ``a``."""
    return _latent(problem, nets["latent_model"], problem.scale_actions(a), cand)


def latent_of_states(problem: Problem, nets: dict, s_n, obs_stats, cand: torch.Tensor):
    """``p_alpha(z_n | s_n)``: mean and log std of the latent of observations ``s_n``.

    Images go through the abstraction's pointwise encoder first (``abstraction_encoder``), and
    its keypoint encoder beside it where there is one (``abstraction_keypoints``).
    """
    return _latent(
        problem, nets["abstraction"], abstraction_inputs(problem, nets, s_n, obs_stats), cand
    )


def abstraction_inputs(problem: Problem, nets: dict, s_n, obs_stats) -> torch.Tensor:
    """What the abstraction's MLP reads: ``s_n`` standardised, then encoded if it is an image
    (the pointwise encoder's coordinates, then any keypoint encoder's keypoints and peaks)."""
    mean, std = obs_stats
    x = (s_n - mean) / std
    if ENCODER in nets:
        features = pixel_features(nets[ENCODER], x, problem.image_shape)
        if KEYPOINTS in nets:
            keypoints = keypoint_features(nets[KEYPOINTS], x, problem.image_shape)
            features = torch.cat([features, keypoints], dim=-1)
        return features
    return x


def pixel_features(layers: Layers, x: torch.Tensor, image_shape) -> torch.Tensor:
    """:func:`backends.core.pixel_encoder_apply` for any leading axes of ``x`` and the weights.

    Flat images ``[..., rows_of_batch, H * W * C]`` to soft-argmax coordinates ``[..., rows, 2C']``:
    ReLU 1x1 convolutions (every pixel of every row through the same, possibly per-copy, weights)
    and the shared core's spatial soft-argmax (the maximum it shifts by held fixed).
    """
    height, width, channels = (int(n) for n in image_shape)
    lead, rows = x.shape[:-2], x.shape[-2]
    h = x.reshape(*lead, rows * height * width, channels)
    for weight, bias in layers:
        h = torch.relu(torch.matmul(h, weight) + bias.unsqueeze(-2))
    maps = h.reshape(-1, height * width, h.shape[-1])
    coordinates = core.spatial_soft_argmax(maps, height, width, detach=torch.Tensor.detach)
    return coordinates.reshape(*lead, rows, coordinates.shape[-1])


def keypoint_features(layers: Layers, x: torch.Tensor, image_shape) -> torch.Tensor:
    """:func:`backends.core.keypoint_encoder_apply` for any leading axes of ``x``: flat images
    ``[..., rows, H * W * C]`` to keypoints and peaks ``[..., rows, 3K]`` (shared weights)."""
    lead = x.shape[:-1]
    flat = x.reshape(-1, x.shape[-1])
    features = core.keypoint_encoder_apply(layers, flat, image_shape, torch.Tensor.detach)
    return features.reshape(*lead, features.shape[-1])


def kl_critic_values(problem: Problem, kl_layers: Layers, a: torch.Tensor, cand) -> torch.Tensor:
    """Non-negative KL estimates of every ensemble member: ``[..., members, rows]``.

    ``a`` is ``[..., rows, A]`` (every member scores the same actions) or ``[..., members, rows,
    A]`` (each its own).
    """
    x = with_candidate(problem.scale_actions(a), cand)
    if x.dim() < kl_layers[0][0].dim():
        x = x.unsqueeze(-3)
    return F.softplus(dense(kl_layers, x, problem.reward_activation)[..., 0])


def posterior_log_prob(problem: Problem, nets, a, u, side, latent_noise, cand) -> torch.Tensor:
    """``log q(z | z_n)`` per skill, ``z_n ~ p_eta(. | a)`` reparameterised by ``latent_noise``."""
    mean, log_std = latent_of_actions(problem, nets, a, cand)
    z_n = mean + torch.exp(log_std) * latent_noise
    q_mean, q_log_std = gaussian(problem, nets["posterior"], z_n, cand)
    unit = core.gaussian_log_prob(u, q_mean, q_log_std)
    return core.skill_log_prob(unit, problem.skill_dim, side)


def latent_kl(problem: Problem, nets, a, s_n, obs_stats, cand) -> torch.Tensor:
    """Closed-form ``KL(p_eta(. | a) || p_alpha(. | s_n))`` per transition."""
    mean_p, log_std_p = latent_of_actions(problem, nets, a, cand)
    mean_q, log_std_q = latent_of_states(problem, nets, s_n, obs_stats, cand)
    return core.gaussian_kl(mean_p, log_std_p, mean_q, log_std_q)


def replay_kl(
    problem: Problem, nets, a_r, s_r, obs_stats, kl_noise, cand, balanced: bool = False
) -> torch.Tensor:
    """Eq. 7's second term per replay transition, closed-form or the paper's one sample.

    ``balanced``: the gradient is split between the latent model and the abstraction by
    ``problem.kl_balance`` (:func:`backends.core.balanced_kl`); the value is the same.
    """
    mean_p, log_std_p = latent_of_actions(problem, nets, a_r, cand)
    mean_q, log_std_q = latent_of_states(problem, nets, s_r, obs_stats, cand)
    balance = problem.kl_balance if balanced else 0.5
    if problem.kl_estimator != "one-sample":
        p, kl_fn = (mean_p, log_std_p), core.gaussian_kl
    else:
        p = (mean_p + torch.exp(log_std_p) * kl_noise, mean_p, log_std_p)
        kl_fn = core.gaussian_kl_one_sample
    return core.balanced_kl(kl_fn, p, (mean_q, log_std_q), balance, torch.Tensor.detach)


def ensemble_std(values: torch.Tensor) -> torch.Tensor:
    """Spread over the members axis (``-2``), with a finite gradient at zero spread."""
    if values.shape[-2] == 1:
        return torch.zeros_like(values[..., 0, :])
    return torch.sqrt(torch.var(values, dim=-2, correction=0) + 1e-8)


def kl_penalty(problem: Problem, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """From ``[..., members, rows]``: the mean KL prediction, and mean + pessimism x std."""
    kl_mean = torch.mean(values, dim=-2)
    penalty = torch.mean(kl_mean + problem.kl_pessimism * ensemble_std(values), dim=-1)
    return torch.mean(kl_mean, dim=-1), penalty


def skillset_reward(problem: Problem, nets, theta, log_side, u, latent_noise, cand) -> dict:
    """The reward ``R(s0, l, theta)`` of a skillset and its terms, on one batch of skills ``u``."""
    side = torch.exp(log_side)
    a = problem.actions(theta, side * u)
    log_q = torch.mean(posterior_log_prob(problem, nets, a, u, side, latent_noise, cand))
    kl_pred, kl_penalty_value = kl_penalty(
        problem, kl_critic_values(problem, nets["kl_critic"], a, cand)
    )
    h_z = core.skill_entropy(problem.skill_dim, side)
    return {
        "reward": core.reward(h_z, log_q, kl_penalty_value),
        "h_z": h_z,
        "log_q": log_q,
        "kl_pred": kl_pred,
        "kl_penalty": kl_penalty_value,
    }


def reward_function_terms(
    problem: Problem, nets, a, u, side, latent_noise, a_r, s_r, obs_stats, kl_noise, cand, cand_r
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row ``log q(z | z_n)`` of the candidate's skills and per-row replay KL (Eq. 7's terms).

    ``a`` are the candidate skillset's actions for skills ``u`` (computed without gradient: the
    skillset is held fixed while its reward functions learn).
    """
    log_q = posterior_log_prob(problem, nets, a, u, side, latent_noise, cand)
    kl = replay_kl(problem, nets, a_r, s_r, obs_stats, kl_noise, cand_r, balanced=True)
    return log_q, kl


def kl_critic_loss(problem: Problem, kl_layers, nets, a_rk, s_rk, obs_stats, kl_noise, cand):
    """Regression of each member on the replay KL of its own batch ``[..., members, batch]``.

    Returns the per-copy mean squared error ``[...]`` and the mean target. The targets come from
    the latent model and abstraction, held fixed; the member axis is folded into the rows for them.
    ``cand`` is ``[F]`` (shared networks) or ``[..., 1, F]`` (one value per copy).
    """
    lead, members, batch = a_rk.shape[:-3], a_rk.shape[-3], a_rk.shape[-2]
    targets = replay_kl(
        problem,
        nets,
        a_rk.reshape(*lead, members * batch, a_rk.shape[-1]),
        s_rk.reshape(*lead, members * batch, s_rk.shape[-1]),
        obs_stats,
        kl_noise.reshape(*lead, members * batch, kl_noise.shape[-1]),
        cand,
    ).reshape(*lead, members, batch).detach()
    member_cand = cand.unsqueeze(-3) if cand.dim() >= 2 else cand
    predictions = kl_critic_values(problem, kl_layers, a_rk, member_cand)
    return torch.mean((predictions - targets) ** 2, dim=(-2, -1)), torch.mean(targets)


def candidate_grads_and_rewards(
    problem: Problem,
    depths: dict[str, int],
    params: list[torch.Tensor],
    kl_layers: Layers,
    a: torch.Tensor,
    side_c: torch.Tensor,
    rows: dict[str, torch.Tensor],
    obs_stats,
    cand,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """A set of copies' Eq.-7 gradient over their candidates and each candidate's reward.

    ``a`` ``[*lead, count * batch, action_dim]`` are the candidates' actions on shared skills,
    ``side_c`` ``[*lead, count]`` their sides, ``rows`` the per-row inputs (``u``,
    ``latent_noise``, ``a_r``, ``s_r``, ``kl_noise``, ``side``). The gradient is of the sum over
    copies of the mean over candidates; the rewards ``[*lead, count]`` use the copies' KL critics.
    The ``per-parameter`` and ``paper`` copy steps share it (as JAX's
    ``objective.candidate_loss_and_reward``).
    """
    lead, count = side_c.shape[:-1], side_c.shape[-1]

    def loss(trainable):
        nets = networks.unflatten(trainable, depths)
        log_q, kl = reward_function_terms(
            problem, nets, a, rows["u"], rows["side"], rows["latent_noise"], rows["a_r"],
            rows["s_r"], obs_stats, rows["kl_noise"], cand, cand,
        )
        losses = -core.reward_function_objective(torch.mean(log_q, -1), torch.mean(kl, -1))
        return torch.sum(losses), log_q

    grads, (_, log_q) = torch.func.grad_and_value(loss, has_aux=True)(params)
    log_q_c = torch.mean(log_q.reshape(*lead, count, -1), -1)
    values = kl_critic_values(problem, kl_layers, a, cand)
    values = values.reshape(*lead, -1, count, log_q.shape[-1] // count).transpose(-3, -2)
    _, penalty = kl_penalty(problem, values)
    return grads, core.reward(core.skill_entropy(problem.skill_dim, side_c), log_q_c, penalty)
