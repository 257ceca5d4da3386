"""``policy.centre_outputs``: the first skills grip both ways, on every seed and both backends.

In ``four-rooms-pick-place`` a grip acts by its sign; a randomly initialised policy can leave a
grip closed or open for nearly every skill at some step (seed 11: 7% of the skills grip at step
2), and seeds 9 and 11 of the preset never carry the object (``docs/algorithm.md``, "Seeds that
never grip both ways"). Centring the policy's initial outputs over the first skill cube starts
every step's grip balanced; it is an option, not in the preset, because it did not reliably
make those seeds carry. These tests fail when the centring is removed from the code.
"""

from __future__ import annotations

import numpy as np
import pytest

from backends import policy_init
from opeb_cli.config import policy_sizes_of, policy_start_input
from opeb_cli.resolve import resolve_config

PICK_PLACE = "four-rooms-pick-place"
BIASED_SEEDS = (9, 11)  # without centring: grip shares as low as 0.07 or as high as 0.98
GRIPS = slice(2, None, 3)  # each primitive step's (dx, dy, grip): the grips of the 5 steps


def _grip_shares(theta: np.ndarray, config, env) -> np.ndarray:
    """Share of fresh skills of the initial cube whose grip is closed (> 0), per step."""
    rng = np.random.default_rng(1)
    z = ((rng.uniform(-0.5, 0.5, (4096, env.skill_dim))) * config.skill_side.initial).astype(
        np.float32
    )
    sizes = policy_sizes_of(config, env)
    s0 = np.asarray(policy_start_input(env), np.float32)
    out = policy_init.policy_outputs(theta, sizes, s0, z, config.policy.activation)
    return np.mean(out[:, GRIPS] > 0, axis=0)  # the grip's bounds are +-1: its sign is out's


def test_centring_moves_only_the_output_bias_and_zeroes_the_mean_output():
    rng = np.random.default_rng(0)
    sizes, s0, side = (2 + 3, 8, 4), np.array([0.3, -0.2], np.float32), 2.0
    theta = rng.normal(0, 1, 5 * 8 + 8 + 8 * 4 + 4).astype(np.float32)
    theta[-4:] += 3.0  # a strong bias
    centred = policy_init.centred_policy(theta, sizes, s0, side, "tanh")
    np.testing.assert_array_equal(centred[:-4], theta[:-4])
    assert np.all(np.abs(centred[-4:] - theta[-4:]) > 1.0)
    z = policy_init.centring_skills(3, side)
    mean = policy_init.policy_outputs(centred, sizes, s0, z, "tanh").mean(axis=0)
    np.testing.assert_allclose(mean, 0.0, atol=1e-5)
    # deterministic: the same theta is centred the same way, whatever called it
    again = policy_init.centred_policy(theta, sizes, s0, side, "tanh")
    np.testing.assert_array_equal(again, centred)


@pytest.mark.parametrize("backend", ["jax", "torch"])
@pytest.mark.parametrize("seed", BIASED_SEEDS)
def test_a_centred_policy_starts_with_both_grip_signs_at_every_step(backend, seed):
    pytest.importorskip(backend)
    config = resolve_config(None, PICK_PLACE, None, ["policy.centre_outputs=true"], seed, backend)
    if backend == "jax":
        from backends.jax.learner import Learner

        learner = Learner(config)
        theta = np.asarray(learner.state["theta"])
    else:
        from backends.torch.learner import Learner

        learner = Learner(config, device="cpu")
        theta = learner.state.theta.detach().cpu().numpy()
    shares = _grip_shares(theta, config, learner.env)
    assert np.all((shares > 0.35) & (shares < 0.65)), (
        f"seed {seed} ({backend}) grips in {np.round(shares, 2).tolist()} of its first skills "
        "per step: some step's grip hardly varies, so no carry can be seen"
    )


def test_without_centring_those_seeds_start_with_a_one_sided_grip():
    """The premise: the preset's (uncentred) policy of these seeds is one-sided somewhere."""
    pytest.importorskip("jax")
    from backends.jax.learner import Learner

    for seed in BIASED_SEEDS:
        config = resolve_config(None, PICK_PLACE, None, [], seed, "jax")
        learner = Learner(config)
        shares = _grip_shares(np.asarray(learner.state["theta"]), config, learner.env)
        assert np.min(shares) < 0.1 or np.max(shares) > 0.9, (seed, shares)
