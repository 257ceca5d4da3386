"""``backends/core.py`` against explicit NumPy formulas, on NumPy and on JAX inputs.

The reference formulas here are written independently of the code under test (per-dimension
loops, the textbook closed forms, a hand-written network forward with its own slicing), and the
array-API functions must give the same numbers whichever namespace their inputs come from.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backends import core

RTOL = 1e-5


@pytest.fixture(params=["numpy", "jax"])
def to_xp(request):
    """Convert NumPy float32 inputs to the array namespace under test."""
    return np.asarray if request.param == "numpy" else jnp.asarray


def gaussians(rng: np.random.Generator, shape: tuple[int, ...]) -> list[np.ndarray]:
    """``mean_p, log_std_p, mean_q, log_std_q`` as float32 arrays of ``shape``."""
    return [
        rng.normal(0.0, 1.0, shape).astype(np.float32),
        rng.uniform(-1.5, 1.0, shape).astype(np.float32),
        rng.normal(0.0, 1.0, shape).astype(np.float32),
        rng.uniform(-1.5, 1.0, shape).astype(np.float32),
    ]


def reference_log_prob(x: np.ndarray, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    x, mean, std = (np.asarray(v, np.float64) for v in (x, mean, np.exp(log_std)))
    total = np.zeros(x.shape[:-1])
    for i in range(x.shape[-1]):
        var = std[..., i] ** 2
        total += -0.5 * np.log(2 * math.pi * var) - (x[..., i] - mean[..., i]) ** 2 / (2 * var)
    return total


def reference_kl(mean_p, log_std_p, mean_q, log_std_q) -> np.ndarray:
    mp, mq = np.asarray(mean_p, np.float64), np.asarray(mean_q, np.float64)
    sp, sq = np.exp(np.asarray(log_std_p, np.float64)), np.exp(np.asarray(log_std_q, np.float64))
    return np.sum(np.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5, axis=-1)


# --- Gaussians ------------------------------------------------------------------------------


def test_gaussian_log_prob_matches_the_per_dimension_formula(to_xp):
    rng = np.random.default_rng(0)
    x, mean, log_std, _ = gaussians(rng, (4, 6, 3))
    got = core.gaussian_log_prob(to_xp(x), to_xp(mean), to_xp(log_std))
    assert got.shape == (4, 6)
    np.testing.assert_allclose(np.asarray(got), reference_log_prob(x, mean, log_std), rtol=RTOL)


def test_gaussian_log_prob_of_a_standard_normal_at_zero_is_minus_half_d_log_two_pi(to_xp):
    zeros = np.zeros((1, 5), np.float32)
    got = core.gaussian_log_prob(to_xp(zeros), to_xp(zeros), to_xp(zeros))
    np.testing.assert_allclose(np.asarray(got), [-2.5 * math.log(2 * math.pi)], rtol=RTOL)


def test_gaussian_kl_matches_the_closed_form(to_xp):
    params = gaussians(np.random.default_rng(1), (5, 7, 4))
    got = core.gaussian_kl(*(to_xp(p) for p in params))
    assert got.shape == (5, 7)
    np.testing.assert_allclose(np.asarray(got), reference_kl(*params), rtol=1e-4, atol=1e-6)


def test_gaussian_kl_of_a_distribution_with_itself_is_zero(to_xp):
    mean, log_std, _, _ = gaussians(np.random.default_rng(2), (10, 3))
    got = core.gaussian_kl(to_xp(mean), to_xp(log_std), to_xp(mean), to_xp(log_std))
    np.testing.assert_allclose(np.asarray(got), 0.0, atol=1e-6)


def test_gaussian_kl_is_non_negative_on_random_inputs(to_xp):
    params = gaussians(np.random.default_rng(3), (2000, 3))
    got = np.asarray(core.gaussian_kl(*(to_xp(p) for p in params)))
    assert np.all(got >= -1e-6)
    assert np.all(got > 0.0)  # no two of these random Gaussians coincide


_floats = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (4, 3), elements=st.floats(-10.0, 10.0)),
    arrays(np.float64, (4, 3), elements=_floats),
    arrays(np.float64, (4, 3), elements=st.floats(-10.0, 10.0)),
    arrays(np.float64, (4, 3), elements=_floats),
)
def test_gaussian_kl_is_non_negative_and_matches_the_closed_form_everywhere(mp, lsp, mq, lsq):
    got = core.gaussian_kl(mp, lsp, mq, lsq)
    assert np.all(got >= -1e-9)
    np.testing.assert_allclose(got, reference_kl(mp, lsp, mq, lsq), rtol=1e-9, atol=1e-9)


def test_closed_form_kl_is_the_expectation_of_the_one_sample_estimator():
    rng = np.random.default_rng(4)
    mean_p = np.array([0.3, -1.0, 2.0])
    log_std_p = np.array([-0.5, 0.2, 0.0])
    mean_q = np.array([0.0, -0.5, 1.0])
    log_std_q = np.array([0.1, -0.3, 0.4])
    n = 200_000
    sample = mean_p + np.exp(log_std_p) * rng.standard_normal((n, 3))
    estimates = core.gaussian_kl_one_sample(sample, mean_p, log_std_p, mean_q, log_std_q)
    assert estimates.shape == (n,)
    closed = float(core.gaussian_kl(mean_p, log_std_p, mean_q, log_std_q))
    standard_error = estimates.std() / math.sqrt(n)
    assert abs(estimates.mean() - closed) < 3 * standard_error


def test_one_sample_kl_is_the_log_density_ratio(to_xp):
    x, mp, lsp, mq = gaussians(np.random.default_rng(5), (8, 2))
    lsq = np.zeros_like(lsp)
    got = core.gaussian_kl_one_sample(*(to_xp(v) for v in (x, mp, lsp, mq, lsq)))
    expected = reference_log_prob(x, mp, lsp) - reference_log_prob(x, mq, lsq)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-5)


# --- the skill cube and the reward -------------------------------------------------------------


@pytest.mark.parametrize("d", [1, 2, 4])
@pytest.mark.parametrize("side", [0.25, 1.0, 3.0])
def test_skill_entropy_is_d_log_l(to_xp, d, side):
    got = core.skill_entropy(d, to_xp(np.float32(side)))
    np.testing.assert_allclose(np.asarray(got), d * math.log(side), rtol=RTOL, atol=1e-6)


def test_skill_log_prob_subtracts_d_log_l_from_the_unit_log_density(to_xp):
    unit = np.array([-1.0, 0.5, 3.0], np.float32)
    side = np.float32(2.5)
    got = core.skill_log_prob(to_xp(unit), 3, to_xp(side))
    np.testing.assert_allclose(np.asarray(got), unit - 3 * math.log(2.5), rtol=RTOL)


def test_skill_log_prob_is_the_change_of_variables_density_on_z():
    # q on u = z / l is N(mu, sigma); the same q on z is N(l mu, l sigma).
    rng = np.random.default_rng(6)
    d, side = 2, 3.7
    u = rng.uniform(-0.5, 0.5, (100, d))
    mu, log_std = u + 0.05 * rng.standard_normal((100, d)), np.full((100, d), -2.0)
    on_u = core.skill_log_prob(core.gaussian_log_prob(u, mu, log_std), d, np.float64(side))
    on_z = core.gaussian_log_prob(side * u, side * mu, log_std + math.log(side))
    np.testing.assert_allclose(on_u, on_z, rtol=1e-12)


def test_entropy_and_log_q_terms_cancel_the_skill_side_when_q_lives_on_u():
    # H(Z|l) + E[log q(z)] = E[log q_u(u)] with u ~ U[-1/2, 1/2]^d whatever l is.
    rng = np.random.default_rng(7)
    d = 3
    u = rng.uniform(-0.5, 0.5, (5000, d))
    mu, log_std = u + 0.1 * rng.standard_normal(u.shape), np.full(u.shape, -1.5)
    unit = core.gaussian_log_prob(u, mu, log_std)
    totals = []
    for side in (0.3, 1.0, 2.0, 10.0):
        side = np.float64(side)
        totals.append(core.skill_entropy(d, side) + np.mean(core.skill_log_prob(unit, d, side)))
    np.testing.assert_allclose(totals, totals[0], rtol=1e-12)
    np.testing.assert_allclose(totals[0], np.mean(unit), rtol=1e-12)


def test_reward_is_entropy_plus_log_q_minus_kl(to_xp):
    h, log_q, kl = (np.array(v, np.float32) for v in ([1.5, 0.0], [-0.25, 2.0], [0.75, 3.0]))
    got = core.reward(to_xp(h), to_xp(log_q), to_xp(kl))
    np.testing.assert_allclose(np.asarray(got), [0.5, -1.0], rtol=RTOL)


def test_reward_function_objective_is_log_q_minus_replay_kl(to_xp):
    log_q, kl = np.array([2.0, -1.0], np.float32), np.array([0.5, 0.25], np.float32)
    got = core.reward_function_objective(to_xp(log_q), to_xp(kl))
    np.testing.assert_allclose(np.asarray(got), [1.5, -1.25], rtol=RTOL)


# --- networks -------------------------------------------------------------------------------------

ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda h: np.maximum(h, 0.0),
    "elu": lambda h: np.where(h > 0, h, np.expm1(np.minimum(h, 0.0))),
}


def random_layers(rng: np.random.Generator, sizes: list[int], scale: float = 1.0):
    return [
        (
            (scale * rng.standard_normal((n_in, n_out))).astype(np.float32),
            rng.standard_normal(n_out).astype(np.float32),
        )
        for n_in, n_out in zip(sizes[:-1], sizes[1:])
    ]


def reference_forward(layers, x: np.ndarray, activation: str) -> np.ndarray:
    h = np.asarray(x, np.float64)
    for index, (weight, bias) in enumerate(layers):
        h = h @ np.asarray(weight, np.float64) + np.asarray(bias, np.float64)
        if index < len(layers) - 1:
            h = ACTIVATIONS[activation](h)
    return h


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_mlp_apply_matches_a_hand_written_forward(to_xp, activation):
    rng = np.random.default_rng(8)
    sizes = [4, 16, 8, 3]
    layers = random_layers(rng, sizes)
    x = rng.standard_normal((11, 4)).astype(np.float32)
    params = [(to_xp(w), to_xp(b)) for w, b in layers]
    got = core.mlp_apply(params, to_xp(x), activation)
    assert got.shape == (11, 3)
    expected = reference_forward(layers, x, activation)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-4)


def test_mlp_apply_has_a_linear_output_layer():
    layers = [(np.eye(2, dtype=np.float32), np.zeros(2, np.float32))] * 2
    x = np.array([[-3.0, 5.0]], np.float32)
    np.testing.assert_allclose(core.mlp_apply(layers, x, "relu"), [[0.0, 5.0]])
    single = layers[:1]
    np.testing.assert_allclose(core.mlp_apply(single, x, "relu"), x)  # no activation at all


def test_mlp_apply_rejects_an_unknown_activation():
    layers = random_layers(np.random.default_rng(9), [2, 3, 1])
    with pytest.raises(ValueError, match="swish"):
        core.mlp_apply(layers, np.zeros((1, 2), np.float32), "swish")


def test_elu_has_finite_gradients_for_large_pre_activations():
    weight = jnp.full((1, 1), 200.0)
    layers = [(weight, jnp.zeros(1)), (jnp.ones((1, 1)), jnp.zeros(1))]

    def f(w):
        return jnp.sum(core.mlp_apply([(w, layers[0][1]), layers[1]], jnp.array([[1.0], [-1.0]])))

    grad = jax.grad(f)(weight)
    assert bool(jnp.all(jnp.isfinite(grad)))
    np.testing.assert_allclose(np.asarray(grad), [[1.0]], atol=1e-6)  # d/dw of 200 + e^-200 - 1


@pytest.mark.parametrize("sizes", [[4, 3], [4, 16, 10], [7, 5, 6, 2]])
def test_layer_shapes_count_parameters_and_unflatten_agree(to_xp, sizes):
    shapes = core.layer_shapes(sizes)
    assert len(shapes) == len(sizes) - 1
    for (w_shape, b_shape), n_in, n_out in zip(shapes, sizes[:-1], sizes[1:]):
        assert w_shape == (n_in, n_out) and b_shape == (n_out,)
    n = core.count_parameters(sizes)
    assert n == sum(int(np.prod(w)) + int(np.prod(b)) for w, b in shapes)
    layers = random_layers(np.random.default_rng(10), sizes)
    theta = np.concatenate([np.concatenate([w.ravel(), b]) for w, b in layers])
    assert theta.shape == (n,)
    for (w, b), (got_w, got_b) in zip(layers, core.unflatten(to_xp(theta), sizes)):
        np.testing.assert_array_equal(np.asarray(got_w), w)
        np.testing.assert_array_equal(np.asarray(got_b), b)


def test_unflatten_cuts_the_last_axis_of_a_batch_of_parameter_vectors(to_xp):
    sizes = [3, 4, 2]
    thetas = np.random.default_rng(11).standard_normal((2, 5, core.count_parameters(sizes)))
    batched = core.unflatten(to_xp(thetas.astype(np.float32)), sizes)
    for i in range(2):
        for j in range(5):
            single = core.unflatten(thetas[i, j].astype(np.float32), sizes)
            for (bw, bb), (sw, sb) in zip(batched, single):
                np.testing.assert_array_equal(np.asarray(bw)[i, j], sw)
                np.testing.assert_array_equal(np.asarray(bb)[i, j], sb)


def test_gaussian_head_splits_halves_and_clips_log_std_to_minus_nine_two(to_xp):
    out = np.array([[1.0, -2.0, 3.0, -20.0, 0.5, 7.0]], np.float32)
    mean, log_std = core.gaussian_head(to_xp(out))
    np.testing.assert_array_equal(np.asarray(mean), [[1.0, -2.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(log_std), [[-9.0, 0.5, 2.0]])
    assert core.LOG_STD_MIN == -9.0 and core.LOG_STD_MAX == 2.0


# --- the policy -----------------------------------------------------------------------------------

S0 = np.array([-0.5, -0.5], np.float32)
LOW = np.full(10, -0.2, np.float32)
HIGH = np.full(10, 0.2, np.float32)
POLICY_SIZES = [4, 32, 32, 10]


def reference_policy(theta, sizes, s0, z, low, high, activation="tanh") -> np.ndarray:
    theta = np.asarray(theta, np.float64)
    layers, start = [], 0
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        weight = theta[start : start + n_in * n_out].reshape(n_in, n_out)
        start += n_in * n_out
        layers.append((weight, theta[start : start + n_out]))
        start += n_out
    assert start == theta.size
    x = np.concatenate([np.tile(s0, (len(z), 1)), z], axis=1)
    out = reference_forward(layers, x, activation)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    return (high + low) / 2 + (high - low) / 2 * np.tanh(out)


def policy_inputs(seed: int, batch: int = 16, scale: float = 0.3):
    rng = np.random.default_rng(seed)
    theta = (scale * rng.standard_normal(core.count_parameters(POLICY_SIZES))).astype(np.float32)
    z = rng.uniform(-1.0, 1.0, (batch, 2)).astype(np.float32)
    return theta, z


def test_policy_actions_have_shape_batch_by_action_dim_and_match_a_hand_forward(to_xp):
    theta, z = policy_inputs(12)
    got = core.policy_actions(
        to_xp(theta), POLICY_SIZES, to_xp(S0), to_xp(z), to_xp(LOW), to_xp(HIGH)
    )
    assert got.shape == (16, 10)
    expected = reference_policy(theta, POLICY_SIZES, S0, z, LOW, HIGH)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-6)


ASYMMETRIC_LOW = np.linspace(-1.0, 0.0, 10, dtype=np.float32)
ASYMMETRIC_HIGH = np.linspace(0.3, 3.0, 10, dtype=np.float32)


def saturated_actions(to_xp, low, high):
    theta, z = policy_inputs(13, batch=256, scale=1000.0)
    got = core.policy_actions(
        to_xp(theta), POLICY_SIZES, to_xp(S0), to_xp(z), to_xp(low), to_xp(high)
    )
    return np.asarray(got)


def test_policy_actions_stay_inside_the_environment_bounds_for_huge_weights(to_xp):
    got = saturated_actions(to_xp, LOW, HIGH)
    assert np.all(np.isfinite(got))
    assert np.all(got >= LOW) and np.all(got <= HIGH)
    assert np.isclose(got, LOW).any() and np.isclose(got, HIGH).any()  # saturated


def test_policy_actions_stay_within_rounding_of_asymmetric_bounds_for_huge_weights(to_xp):
    got = saturated_actions(to_xp, ASYMMETRIC_LOW, ASYMMETRIC_HIGH)
    assert np.all(np.isfinite(got))
    assert np.all(got >= ASYMMETRIC_LOW - 1e-6) and np.all(got <= ASYMMETRIC_HIGH + 1e-6)
    assert np.isclose(got, ASYMMETRIC_LOW).any() and np.isclose(got, ASYMMETRIC_HIGH).any()


def test_policy_actions_never_leave_asymmetric_bounds_even_by_rounding(to_xp):
    got = saturated_actions(to_xp, ASYMMETRIC_LOW, ASYMMETRIC_HIGH)
    assert np.all(got >= ASYMMETRIC_LOW) and np.all(got <= ASYMMETRIC_HIGH)


def test_policy_actions_agree_on_numpy_and_jax_inputs():
    theta, z = policy_inputs(14, batch=32, scale=0.5)
    on_np = core.policy_actions(theta, POLICY_SIZES, S0, z, LOW, HIGH)
    on_jax = core.policy_actions(
        *(jnp.asarray(v) for v in (theta,)),
        POLICY_SIZES,
        jnp.asarray(S0),
        jnp.asarray(z),
        jnp.asarray(LOW),
        jnp.asarray(HIGH),
    )
    assert isinstance(on_np, np.ndarray) and isinstance(on_jax, jax.Array)
    np.testing.assert_allclose(np.asarray(on_jax), on_np, rtol=1e-5, atol=1e-6)


def test_policy_actions_depend_on_the_raw_skill():
    theta, z = policy_inputs(15, batch=4)
    a = core.policy_actions(theta, POLICY_SIZES, S0, z, LOW, HIGH)
    b = core.policy_actions(theta, POLICY_SIZES, S0, 2.0 * z, LOW, HIGH)
    assert not np.allclose(a, b)


# --- autodiff ---------------------------------------------------------------------------------


def test_jax_gradient_of_gaussian_kl_matches_finite_differences():
    mp, lsp, mq, lsq = (
        np.asarray(v, np.float64) for v in gaussians(np.random.default_rng(16), (3,))
    )

    def kl_np(mean_p):
        return float(core.gaussian_kl(mean_p, lsp, mq, lsq))

    grad = jax.grad(lambda m: core.gaussian_kl(m, *(jnp.asarray(v) for v in (lsp, mq, lsq))))(
        jnp.asarray(mp, jnp.float32)
    )
    eps = 1e-6
    finite = np.array([(kl_np(mp + eps * e) - kl_np(mp - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(np.asarray(grad), finite, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(finite, (mp - mq) * np.exp(-2 * lsq), rtol=1e-6)


def test_jax_gradient_of_gaussian_kl_with_respect_to_log_std_matches_finite_differences():
    mp, lsp, mq, lsq = (
        np.asarray(v, np.float64) for v in gaussians(np.random.default_rng(17), (3,))
    )

    def kl_np(log_std_q):
        return float(core.gaussian_kl(mp, lsp, mq, log_std_q))

    grad = jax.grad(lambda s: core.gaussian_kl(*(jnp.asarray(v) for v in (mp, lsp, mq)), s))(
        jnp.asarray(lsq, jnp.float32)
    )
    eps = 1e-6
    finite = np.array(
        [(kl_np(lsq + eps * e) - kl_np(lsq - eps * e)) / (2 * eps) for e in np.eye(3)]
    )
    np.testing.assert_allclose(np.asarray(grad), finite, rtol=1e-4, atol=1e-5)


def _kl_gradients(balance: float):
    """d KL / d (mean_p, mean_q) of :func:`core.balanced_kl` at one fixed pair, with JAX."""
    mp, lsp = jnp.asarray([0.3, -0.2]), jnp.asarray([-0.5, 0.1])
    mq, lsq = jnp.asarray([-0.1, 0.4]), jnp.asarray([0.2, -0.3])

    def kl(mean_p, mean_q):
        return jnp.sum(
            core.balanced_kl(
                core.gaussian_kl, (mean_p, lsp), (mean_q, lsq), balance, jax.lax.stop_gradient
            )
        )

    return kl(mp, mq), jax.grad(kl, argnums=(0, 1))(mp, mq)


def test_balanced_kl_keeps_the_value_and_splits_the_gradient_between_the_two_sides():
    plain_value, (plain_p, plain_q) = _kl_gradients(0.5)
    value, (grad_p, grad_q) = _kl_gradients(0.8)
    np.testing.assert_allclose(value, plain_value, rtol=RTOL)
    np.testing.assert_allclose(grad_p, 2 * 0.2 * plain_p, rtol=RTOL)
    np.testing.assert_allclose(grad_q, 2 * 0.8 * plain_q, rtol=RTOL)


def test_free_nats_charge_only_the_kl_above_the_floor_and_fall_to_zero():
    one = jnp.float32(1.0)
    np.testing.assert_allclose(core.reward_function_objective(one, jnp.float32(0.5), 1.0, 2.0), -1)
    np.testing.assert_allclose(core.reward_function_objective(one, jnp.float32(3.0), 1.0, 2.0), -2)
    grad = jax.grad(lambda kl: core.reward_function_objective(one, kl, 1.0, 2.0))
    assert float(grad(jnp.float32(0.5))) == 0.0 and float(grad(jnp.float32(3.0))) == -1.0
    steps = jnp.asarray([0.0, 4000.0, 8000.0, 20000.0])
    np.testing.assert_allclose(core.free_nats(steps, 2.0, 8000), [2.0, 1.0, 0.0, 0.0])
    assert core.free_nats(steps, 0.0, 8000) == 0.0 and core.free_nats(steps, 2.0, 0) == 2.0


def _log_ndtr_of(to_xp):
    """The namespace's log Phi (SciPy's for NumPy, as the array API has none)."""
    if to_xp is np.asarray:
        from scipy.special import log_ndtr

        return log_ndtr
    return jax.scipy.special.log_ndtr


@pytest.mark.parametrize(
    "mean, log_std", [(0.0, 2.0), (0.3, -3.0), (0.7, -2.0), (-2.0, -1.0), (0.45, -6.0)]
)
def test_the_truncated_gaussian_is_a_density_on_the_box_above_the_gaussian(
    to_xp, mean, log_std
):
    x = np.linspace(-0.5, 0.5, 40001, dtype=np.float32)[:, None]
    mean_, log_std_ = np.full_like(x, mean), np.full_like(x, log_std)
    log_p = np.asarray(core.truncated_gaussian_log_prob(
        to_xp(x), to_xp(mean_), to_xp(log_std_), 0.5, _log_ndtr_of(to_xp)
    ), np.float64)
    # it integrates to one over [-1/2, 1/2] ...
    assert np.trapezoid(np.exp(log_p), x[:, 0]) == pytest.approx(1.0, abs=2e-3)
    # ... and exceeds the untruncated Gaussian by the log of the mass the box lost
    plain = np.asarray(core.gaussian_log_prob(to_xp(x), to_xp(mean_), to_xp(log_std_)))
    std = math.exp(log_std)
    mass = 0.5 * (math.erfc(-(0.5 - mean) / std / math.sqrt(2)) - math.erfc(
        -(-0.5 - mean) / std / math.sqrt(2)))
    np.testing.assert_allclose(log_p - plain, -math.log(mass), rtol=1e-4, atol=1e-4)


def test_a_wide_truncated_gaussian_is_the_uniform_density_of_the_box():
    x = jnp.asarray([[-0.4, 0.1], [0.49, -0.49]])
    log_p = core.truncated_gaussian_log_prob(
        x, jnp.zeros_like(x), jnp.full_like(x, 2.0), 0.5, jax.scipy.special.log_ndtr
    )
    np.testing.assert_allclose(np.asarray(log_p), 0.0, atol=5e-3)  # log 1 on the unit box


def test_the_interval_mass_keeps_its_precision_in_both_tails():
    log_ndtr = jax.scipy.special.log_ndtr
    low, high = jnp.asarray([8.0, -30.0]), jnp.asarray([9.0, -29.0])
    got = np.asarray(core.interval_log_mass(low, high, log_ndtr), np.float64)
    # references in float64 from the mirrored lower tail
    ref_upper = math.log(0.5 * math.erfc(8.0 / math.sqrt(2)) - 0.5 * math.erfc(9.0 / math.sqrt(2)))
    ref_lower = float(np.log(np.exp(np.float64(log_ndtr(jnp.float32(-29.0))))
                             - np.exp(np.float64(log_ndtr(jnp.float32(-30.0))))))
    np.testing.assert_allclose(got, [ref_upper, ref_lower], rtol=1e-4)
    grads = jax.grad(lambda m: core.interval_log_mass(8.0 - m, 9.0 - m, log_ndtr))(0.0)
    assert np.isfinite(grads)


def test_recentring_the_inner_critic_moves_it_exactly_but_for_the_square_it_cannot_hold():
    rng = np.random.default_rng(5)
    kappa = rng.normal(size=(3, 4))
    dx, dl, per_vl = rng.normal(size=3), 0.4, rng.normal(size=3)
    vx, vl = rng.normal(size=3), rng.normal(size=3)
    moved = core.recentre_inner_critic(kappa, dx, dl, per_vl)
    new = np.sum(core.inner_critic_features(vx, vl) * moved, -1)
    old = np.sum(core.inner_critic_features(vx + dx + per_vl * vl, vl + dl) * kappa, -1)
    np.testing.assert_allclose(old - new, kappa[:, 3] * per_vl * vl**2, rtol=1e-10, atol=1e-12)
    plain = core.recentre_inner_critic(kappa, dx, dl)
    np.testing.assert_allclose(
        np.sum(core.inner_critic_features(vx, vl) * plain, -1),
        np.sum(core.inner_critic_features(vx + dx, vl + dl) * kappa, -1), rtol=1e-10,
    )
