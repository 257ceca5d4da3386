"""The policy's initial outputs centred over the first skill cube (``policy.centre_outputs``).

Framework-neutral, in NumPy: a backend builds its initial ``theta`` as it always does, then hands
it here before the first phase, so both backends centre a given ``theta`` identically.

Why (``docs/algorithm.md``, "Grips the gradient cannot see"): in pick-and-place a grip acts by
its sign, and the pathwise gradient learns what a grip does only from replay transitions whose
grips differ. A randomly initialised output layer has a bias, and over the first skills an
output's mean is that bias plus the hidden layer's mean response; on some seeds it leaves a
grip negative for nearly every skill at some step (four-rooms-pick-place seed 11: 7% of 4,096
skills grip at step 2), the skillset never sees a carry, and it settles without one. Shifting
the output bias by the mean output makes every action average the middle of its bounds, so each
grip takes both signs across the first skills, on every seed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from backends import core

CENTRING_SKILLS = 4096  # skills of the initial cube that centre the outputs
CENTRING_SEED = 0x5EED  # their NumPy stream: the same skills for every run and backend


def centring_skills(skill_dim: int, side: float) -> np.ndarray:
    """The :data:`CENTRING_SKILLS` skills ``[n, skill_dim]``, uniform in the cube of ``side``."""
    rng = np.random.default_rng(CENTRING_SEED)
    return (rng.uniform(-0.5, 0.5, (CENTRING_SKILLS, skill_dim)) * side).astype(np.float32)


def policy_outputs(
    theta: np.ndarray, sizes: Sequence[int], s0: np.ndarray, z: np.ndarray, activation: str
) -> np.ndarray:
    """The policy network's pre-squash outputs ``[n, action_dim]`` for skills ``z``."""
    s0 = np.asarray(s0, np.float32)
    x = np.concatenate([np.broadcast_to(s0, (len(z), len(s0))), z], axis=1)
    return core.mlp_apply(core.unflatten(np.asarray(theta, np.float32), sizes), x, activation)


def centred_policy(
    theta: np.ndarray, sizes: Sequence[int], s0: np.ndarray, side: float, activation: str
) -> np.ndarray:
    """``theta`` (flat, float32) with its output layer's bias shifted so that the pre-squash
    outputs average 0 over :func:`centring_skills`; only the last ``sizes[-1]`` entries change."""
    theta = np.array(theta, dtype=np.float32)
    z = centring_skills(sizes[0] - len(s0), side)
    mean = np.mean(policy_outputs(theta, sizes, s0, z, activation), axis=0)
    theta[-sizes[-1] :] -= mean.astype(np.float32)
    return theta
