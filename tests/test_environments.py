"""``four-rooms`` against its specification in ``shared/docs/environments.md``.

Every array-API function is checked on NumPy and on JAX arrays; ``jax.jit(env.execute)`` must
agree with NumPy for the same noise. The statistical checks (room uniformity, noise scale) use
fixed seeds and tolerances of several standard errors, so they are deterministic.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from environments import (
    NonFiniteActionError,
    UnknownEnvironmentError,
    get_environment,
    names,
)
from environments.four_rooms import FOUR_ROOMS

CENTRES = np.array([(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)], dtype=np.float32)
SIGMA = 0.003
ATOL = 1e-6


@pytest.fixture(params=["numpy", "jax"])
def to_xp(request):
    """Convert NumPy inputs to the array namespace under test (noise dicts included)."""
    convert = np.asarray if request.param == "numpy" else jnp.asarray

    def to(x):
        if isinstance(x, dict):
            return {key: convert(value) for key, value in x.items()}
        return convert(x)

    return to


@pytest.fixture
def env():
    return get_environment("four-rooms")


def zero_noise(batch: int, room: int = 0) -> dict[str, np.ndarray]:
    return {
        "xi": np.zeros((batch, 5, 2), np.float32),
        "room": np.full((batch, 5), room, np.int32),
    }


def random_actions(rng: np.random.Generator, batch: int, scale: float = 0.2) -> np.ndarray:
    return rng.uniform(-scale, scale, (batch, 10)).astype(np.float32)


# --- sizes, start state, noise declaration -------------------------------------------------


def test_declared_sizes_match_the_spec(env):
    assert env.name == "four-rooms"
    assert env.obs_dim == 2
    assert env.action_dim == 10
    assert env.primitive_dim == 2
    assert env.skill_dim == 2
    assert env.truth_dim == 2
    assert env.n_steps == 5
    assert env.description


def test_start_observation_is_centre_of_room_zero_with_zero_offset(env):
    assert env.s0 == (-0.5, -0.5)
    assert env.truth_s0 == (0.0, 0.0)


def test_action_bounds_are_primitive_bounds_tiled_over_five_steps(env):
    assert env.action_low.shape == (10,)
    assert env.action_high.shape == (10,)
    np.testing.assert_allclose(env.action_low, -0.2)
    np.testing.assert_allclose(env.action_high, 0.2)


def test_execute_returns_final_observation_and_truth_of_shape_batch_by_two(env, to_xp):
    rng = np.random.default_rng(0)
    a = random_actions(rng, 64)
    s_n, truth = env.execute(to_xp(a), to_xp(env.sample_noise(rng, 64)))
    assert s_n.shape == (64, 2)
    assert truth.shape == (64, 2)


def test_execute_is_the_last_step_of_rollout(env, to_xp):
    rng = np.random.default_rng(1)
    a, noise = random_actions(rng, 64), env.sample_noise(rng, 64)
    observations, offsets = env.rollout(to_xp(a), to_xp(noise))
    assert observations.shape == (64, 5, 2)
    assert offsets.shape == (64, 5, 2)
    s_n, truth = env.execute(to_xp(a), to_xp(noise))
    np.testing.assert_array_equal(np.asarray(s_n), np.asarray(observations)[:, -1])
    np.testing.assert_array_equal(np.asarray(truth), np.asarray(offsets)[:, -1])


def test_sample_noise_has_declared_shapes_dtypes_and_ranges(env):
    noise = env.sample_noise(np.random.default_rng(2), 4000)
    assert set(noise) == {"xi", "room"}
    xi, room = noise["xi"], noise["room"]
    assert xi.shape == (4000, 5, 2)
    assert np.issubdtype(xi.dtype, np.floating)
    assert abs(float(xi.mean())) < 0.02
    assert abs(float(xi.std()) - 1.0) < 0.02
    assert room.shape == (4000, 5)
    assert np.issubdtype(room.dtype, np.integer)
    assert room.min() == 0 and room.max() == 3


def test_sample_noise_is_reproducible_from_the_generator_seed(env):
    first = env.sample_noise(np.random.default_rng(3), 5)
    second = env.sample_noise(np.random.default_rng(3), 5)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])


# --- clipping -----------------------------------------------------------------------------


def test_primitive_actions_beyond_bounds_behave_exactly_like_the_bounds(env, to_xp):
    rng = np.random.default_rng(4)
    a = rng.uniform(-2.0, 2.0, (64, 10)).astype(np.float32)
    noise = env.sample_noise(rng, 64)
    s_wide, t_wide = env.execute(to_xp(a), to_xp(noise))
    s_clip, t_clip = env.execute(to_xp(np.clip(a, -0.2, 0.2)), to_xp(noise))
    np.testing.assert_array_equal(np.asarray(s_wide), np.asarray(s_clip))
    np.testing.assert_array_equal(np.asarray(t_wide), np.asarray(t_clip))


def test_offsets_never_leave_the_walls_even_for_huge_actions_and_noise(env, to_xp):
    rng = np.random.default_rng(5)
    a = rng.uniform(-50.0, 50.0, (64, 10)).astype(np.float32)
    noise = env.sample_noise(rng, 64)
    noise["xi"] = noise["xi"] * 500.0  # 0.003 * 500 = 1.5 per step: far beyond the walls
    _, offsets = env.rollout(to_xp(a), to_xp(noise))
    offsets = np.asarray(offsets)
    assert offsets.min() >= -0.4 - ATOL
    assert offsets.max() <= 0.4 + ATOL
    assert np.isclose(offsets, 0.4).any() and np.isclose(offsets, -0.4).any()


def test_pushing_the_maximum_five_times_stops_at_the_wall(env, to_xp):
    a = np.full((3, 10), 0.2, np.float32)
    a[1] = -0.2
    a[2, 0::2], a[2, 1::2] = 0.2, -0.2  # +x, -y
    s_n, truth = env.execute(to_xp(a), to_xp(zero_noise(3)))
    expected = np.array([(0.4, 0.4), (-0.4, -0.4), (0.4, -0.4)], np.float32)
    np.testing.assert_allclose(np.asarray(truth), expected, atol=ATOL)
    np.testing.assert_allclose(np.asarray(s_n), CENTRES[0] + expected, atol=ATOL)


def test_offset_is_the_clipped_running_sum_not_the_clipped_total(env, to_xp):
    # x: +0.2, +0.2, +0.2, -0.2, -0.2 -> 0.2, 0.4, 0.4 (wall), 0.2, 0.0 (plain sum: 0.2)
    # y: -0.2, -0.2, -0.2, +0.2, +0.1 -> -0.2, -0.4, -0.4, -0.2, -0.1 (plain sum: -0.3)
    a = np.array([[0.2, -0.2, 0.2, -0.2, 0.2, -0.2, -0.2, 0.2, -0.2, 0.1]], np.float32)
    _, offsets = env.rollout(to_xp(a), to_xp(zero_noise(1)))
    expected = np.array([[(0.2, -0.2), (0.4, -0.4), (0.4, -0.4), (0.2, -0.2), (0.0, -0.1)]])
    np.testing.assert_allclose(np.asarray(offsets), expected, atol=ATOL)


def test_noise_enters_before_the_wall_clip(env, to_xp):
    # At the wall, noise pushing outwards is clipped away; noise pushing inwards moves it.
    a = np.full((2, 10), 0.2, np.float32)
    noise = zero_noise(2)
    noise["xi"][0, 4] = (1.0, 1.0)
    noise["xi"][1, 4] = (-1.0, -1.0)
    _, truth = env.execute(to_xp(a), to_xp(noise))
    # row 1: 0.4 + 0.2 - 0.003 = 0.597 -> still clipped to the wall
    np.testing.assert_allclose(np.asarray(truth), [(0.4, 0.4), (0.4, 0.4)], atol=ATOL)
    a[1, 8:] = -0.2  # last step inwards: 0.4 - 0.2 - 0.003
    _, truth = env.execute(to_xp(a), to_xp(noise))
    np.testing.assert_allclose(np.asarray(truth)[1], (0.197, 0.197), atol=ATOL)


# --- relocation -----------------------------------------------------------------------------


@pytest.mark.parametrize("room", [0, 1, 2, 3])
def test_room_index_maps_to_the_spec_centres(env, to_xp, room):
    a = np.zeros((1, 10), np.float32)
    s_n, _ = env.execute(to_xp(a), to_xp(zero_noise(1, room)))
    np.testing.assert_allclose(np.asarray(s_n)[0], CENTRES[room], atol=ATOL)


def test_observation_is_room_centre_plus_offset_at_every_step(env, to_xp):
    rng = np.random.default_rng(6)
    a, noise = random_actions(rng, 64, scale=0.5), env.sample_noise(rng, 64)
    observations, offsets = env.rollout(to_xp(a), to_xp(noise))
    expected = CENTRES[noise["room"]] + np.asarray(offsets)
    np.testing.assert_allclose(np.asarray(observations), expected, atol=ATOL)


def test_the_room_of_step_t_is_room_noise_column_t(env, to_xp):
    a = np.zeros((1, 10), np.float32)
    noise = zero_noise(1)
    noise["room"][0] = (3, 1, 0, 2, 1)
    observations, _ = env.rollout(to_xp(a), to_xp(noise))
    np.testing.assert_allclose(np.asarray(observations)[0], CENTRES[[3, 1, 0, 2, 1]], atol=ATOL)


def test_last_room_is_uniform_over_four_and_changes_between_steps(env):
    rng = np.random.default_rng(7)
    n = 40_000
    a, noise = random_actions(rng, n), env.sample_noise(rng, n)
    observations, offsets = env.rollout(a, noise)
    # The walls keep |offset| <= 0.4 < 0.5, so the quadrant of an observation is its room.
    quadrant = (observations[..., 0] > 0).astype(int) + 2 * (observations[..., 1] > 0)
    np.testing.assert_array_equal(quadrant, noise["room"])
    counts = np.bincount(quadrant[:, -1], minlength=4)
    chi2 = float(np.sum((counts - n / 4) ** 2 / (n / 4)))
    assert chi2 < 16.27, counts  # 99.9% quantile of chi-square with 3 degrees of freedom
    changed = float(np.mean(quadrant[:, 1:] != quadrant[:, :-1]))
    assert abs(changed - 0.75) < 5 * math.sqrt(0.75 * 0.25 / (n * 4))


def test_truth_does_not_depend_on_the_room_noise(env, to_xp):
    rng = np.random.default_rng(8)
    a, noise = random_actions(rng, 64, scale=0.4), env.sample_noise(rng, 64)
    other = dict(noise, room=(noise["room"] + 1 + rng.integers(0, 3, noise["room"].shape)) % 4)
    assert np.all(other["room"] != noise["room"])
    s_a, t_a = env.execute(to_xp(a), to_xp(noise))
    s_b, t_b = env.execute(to_xp(a), to_xp(other))
    np.testing.assert_array_equal(np.asarray(t_a), np.asarray(t_b))
    assert not np.allclose(np.asarray(s_a), np.asarray(s_b))


# --- noise scale ------------------------------------------------------------------------------


def test_final_offset_std_with_zero_actions_is_sigma_sqrt_five(env):
    n = 40_000
    noise = env.sample_noise(np.random.default_rng(9), n)
    _, truth = env.execute(np.zeros((n, 10), np.float32), noise)
    expected = SIGMA * math.sqrt(5)
    np.testing.assert_allclose(truth.std(axis=0), expected, rtol=0.03)
    assert np.all(np.abs(truth.mean(axis=0)) < 5 * expected / math.sqrt(n))


def test_noise_moves_the_offset_by_point_zero_zero_three_xi_per_step(env, to_xp):
    noise = zero_noise(1)
    noise["xi"][0] = np.arange(10, dtype=np.float32).reshape(5, 2)
    _, truth = env.execute(to_xp(np.zeros((1, 10), np.float32)), to_xp(noise))
    expected = SIGMA * noise["xi"][0].sum(axis=0)
    np.testing.assert_allclose(np.asarray(truth)[0], expected, atol=ATOL)


# --- determinism, backends, validation ------------------------------------------------------------


def test_same_noise_gives_identical_observations(env, to_xp):
    rng = np.random.default_rng(10)
    a, noise = random_actions(rng, 64), env.sample_noise(rng, 64)
    first = env.execute(to_xp(a), to_xp(noise))
    second = env.execute(to_xp(a), to_xp(noise))
    for x, y in zip(first, second):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_numpy_eager_jax_and_jitted_jax_agree_for_the_same_noise(env):
    rng = np.random.default_rng(11)
    a, noise = random_actions(rng, 64, scale=0.3), env.sample_noise(rng, 64)
    s_np, t_np = env.execute(a, noise)
    s_jit, t_jit = jax.jit(env.execute)(
        jnp.asarray(a), {k: jnp.asarray(v) for k, v in noise.items()}
    )
    assert isinstance(s_jit, jax.Array)
    np.testing.assert_allclose(np.asarray(s_jit), s_np, atol=ATOL)
    np.testing.assert_allclose(np.asarray(t_jit), t_np, atol=ATOL)


def test_execute_keeps_the_float_dtype_of_the_actions(env):
    noise = zero_noise(2)
    s32, t32 = env.execute(np.zeros((2, 10), np.float32), noise)
    s64, t64 = env.execute(np.zeros((2, 10), np.float64), noise)
    assert s32.dtype == t32.dtype == np.float32
    assert s64.dtype == t64.dtype == np.float64


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_validate_actions_rejects_non_finite_actions_naming_the_environment(env, bad):
    a = np.zeros((3, 10), np.float32)
    a[1, 4] = bad
    with pytest.raises(NonFiniteActionError, match="four-rooms") as info:
        env.validate_actions(a)
    assert isinstance(info.value, ValueError)
    assert "1 of 3" in str(info.value)


@pytest.mark.parametrize("shape", [(10,), (3, 9), (3, 11), (2, 5, 2)])
def test_validate_actions_rejects_a_wrong_shape(env, shape):
    with pytest.raises(ValueError, match="four-rooms"):
        env.validate_actions(np.zeros(shape, np.float32))


def test_validate_actions_returns_valid_actions_as_float32(env):
    a = np.full((2, 10), 0.7, np.float64)
    out = env.validate_actions(a)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, a.astype(np.float32))  # clipping is execute's job


# --- registry -------------------------------------------------------------------------------------


def test_registry_returns_four_rooms():
    assert "four-rooms" in names()
    assert get_environment("four-rooms") is FOUR_ROOMS


def test_unknown_environment_error_lists_the_valid_names():
    with pytest.raises(UnknownEnvironmentError) as info:
        get_environment("five-rooms")
    message = str(info.value)
    assert "five-rooms" in message
    assert "four-rooms" in message
    assert isinstance(info.value, KeyError)


# --- the reference bound quoted in the spec ------------------------------------------------------


def test_gaussian_channel_bound_quoted_in_the_spec_is_six_point_seven_two_nats():
    sigma_n = SIGMA * math.sqrt(5)
    bound = 2 * math.log(0.8 / (sigma_n * math.sqrt(2 * math.pi * math.e)))
    assert bound == pytest.approx(6.72, abs=0.005)
    # The same number as log(room area) minus the entropy of the 2-D terminal noise.
    noise_entropy = 2 * 0.5 * math.log(2 * math.pi * math.e * sigma_n**2)
    assert bound == pytest.approx(2 * math.log(0.8) - noise_entropy, rel=1e-12)
