"""The three task environments against their specification in ``shared/docs/environments.md``.

``four-rooms-pick-place``, ``qr-nav`` and ``qr-pick-place``. Expected values come from the spec,
written out here independently of the code under test: small float64 NumPy reference
implementations of the dynamics (walk, walls, carry rule), of the QR-code background and of the
bilinear sprites (explicit floor / fraction interpolation, not tent functions), plus hand-derived
scenarios. Every array-API function is checked on NumPy and on JAX arrays, and
``jax.jit(env.execute)`` must agree with NumPy for the same noise. The statistical checks use
fixed seeds and tolerances of several standard errors, so they are deterministic.

The spec calls the background pattern ``B`` and leaves the colour noise unnamed; the tests find
both noise entries by their declared shape ((13, 13) and (2, 3), uniform), not by their names.
Where the spec is silent the tests follow the choices documented in the module docstrings: ``B = 1``
where the pattern noise is below 0.5, colour ``0.1 + 0.6 u``, and ``s0`` of an image task is the
start scene on the constant 0.4 background.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from environments import NonFiniteActionError, get_environment, names
from environments.four_rooms_pick_place import FOUR_ROOMS_PICK_PLACE
from environments.qr_nav import QR_NAV
from environments.qr_pick_place import QR_PICK_PLACE

CENTRES = np.array([(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)])
SIGMA = 0.003
ATOL = 1e-6
IMG_ATOL = 2e-5
SIZE = 13
BATCH = 64  # one batch size for the random tests: eager JAX compiles each op once per shape


class Spec(NamedTuple):
    step: float  # primitive move bound
    arena: float  # clip bound of every position / offset
    reach: float | None
    agent0: tuple[float, float]
    obj0: tuple[float, float] | None
    primitive_dim: int
    obs_dim: int
    skill_dim: int
    truth_dim: int
    image: bool


SPEC = {
    "four-rooms-pick-place": Spec(0.2, 0.4, 0.15, (0.0, 0.0), (0.1, 0.0), 3, 4, 4, 4, False),
    "qr-nav": Spec(0.4, 1.0, None, (0.0, 0.0), None, 2, 507, 2, 2, True),
    "qr-pick-place": Spec(0.4, 1.0, 0.3, (0.0, 0.0), (0.2, 0.0), 3, 507, 4, 4, True),
}
ALL = tuple(SPEC)
PICK_PLACE = ("four-rooms-pick-place", "qr-pick-place")
IMAGES = ("qr-nav", "qr-pick-place")


@pytest.fixture(params=["numpy", "jax"])
def backend(request):
    return request.param


@pytest.fixture
def to_xp(backend):
    """Convert NumPy inputs to the array namespace under test (noise dicts included)."""
    convert = np.asarray if backend == "numpy" else jnp.asarray

    def to(x):
        if isinstance(x, dict):
            return {key: convert(value) for key, value in x.items()}
        return convert(x)

    return to


def run(env, to_xp, a, noise):
    s_n, truth = env.execute(to_xp(a), to_xp(noise))
    return np.asarray(s_n, np.float64), np.asarray(truth, np.float64)


# --- noise helpers ------------------------------------------------------------------------------


def key_of(env, shape: tuple[int, ...], kind: str) -> str:
    keys = [k for k, s in env.noise.items() if tuple(s.shape) == shape and s.kind == kind]
    assert len(keys) == 1, env.noise
    return keys[0]


def pattern_key(env) -> str:
    return key_of(env, (SIZE, SIZE), "uniform")


def colours_key(env) -> str:
    return key_of(env, (2, 3), "uniform")


def quiet_noise(env, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Zero step noise, room 0, and (for the image tasks) a random background."""
    noise = env.sample_noise(np.random.default_rng(seed), batch)
    noise["xi"] = np.zeros_like(noise["xi"])
    if "room" in noise:
        noise["room"] = np.zeros_like(noise["room"])
    return noise


def plan(name: str, moves, grips=None) -> np.ndarray:
    """One open-loop action ``[1, action_dim]`` from five ``(dx, dy)`` moves and five grips."""
    moves = np.asarray(moves, np.float64).reshape(5, 2)
    if SPEC[name].primitive_dim == 3:
        grips = np.full(5, -1.0) if grips is None else np.asarray(grips, np.float64)
        moves = np.concatenate([moves, grips[:, None]], axis=1)
    return moves.reshape(1, -1).astype(np.float32)


def random_actions(name: str, rng, batch: int, factor: float = 1.0) -> np.ndarray:
    s = SPEC[name]
    u = rng.uniform(-factor * s.step, factor * s.step, (batch, 5, s.primitive_dim))
    if s.primitive_dim == 3:
        u[..., 2] = rng.uniform(-factor, factor, (batch, 5))
    return u.reshape(batch, -1).astype(np.float32)


# --- reference implementations (float64 NumPy, written from the spec) -----------------------------


def ref_dynamics(name: str, a: np.ndarray, xi: np.ndarray):
    """Final agent position / offset ``[b, 2]`` and object ``[b, 2]`` (``None`` for qr-nav)."""
    s = SPEC[name]
    b = a.shape[0]
    u = np.asarray(a, np.float64).reshape(b, 5, s.primitive_dim)
    move = np.clip(u[..., :2], -s.step, s.step)
    xi = np.asarray(xi, np.float64)
    agent = np.tile(np.asarray(s.agent0), (b, 1))
    obj = None if s.obj0 is None else np.tile(np.asarray(s.obj0), (b, 1))
    for t in range(5):
        new = np.clip(agent + move[:, t] + SIGMA * xi[:, t], -s.arena, s.arena)
        if obj is not None:
            distance = np.sqrt(np.sum((agent - obj) ** 2, axis=1))
            holds = (u[:, t, 2] > 0) & (distance <= s.reach)
            obj = np.where(holds[:, None], np.clip(obj + (new - agent), -s.arena, s.arena), obj)
        agent = new
    return agent, obj


def ref_truth(name: str, a, noise) -> np.ndarray:
    agent, obj = ref_dynamics(name, a, noise["xi"])
    return agent if obj is None else np.concatenate([agent, obj], axis=1)


def ref_weights(p: np.ndarray) -> np.ndarray:
    """Bilinear weights ``[b, 13, 13]`` (row = y, col = x) by floor and fraction."""
    p = np.asarray(p, np.float64)
    g = (p + 1) / 2 * (SIZE - 1)
    i0 = np.minimum(np.floor(g), SIZE - 2).astype(int)
    f = g - i0
    ix, iy, fx, fy = i0[:, 0], i0[:, 1], f[:, 0], f[:, 1]
    rows = np.arange(p.shape[0])
    w = np.zeros((p.shape[0], SIZE, SIZE))
    w[rows, iy, ix] += (1 - fy) * (1 - fx)
    w[rows, iy, ix + 1] += (1 - fy) * fx
    w[rows, iy + 1, ix] += fy * (1 - fx)
    w[rows, iy + 1, ix + 1] += fy * fx
    return w


def ref_colours(env, noise) -> np.ndarray:
    return 0.1 + 0.6 * np.asarray(noise[colours_key(env)], np.float64)  # [b, 2, 3]


def ref_background(env, noise) -> np.ndarray:
    """``B c_1 + (1 - B) c_2`` with ``B = pattern < 0.5`` (the documented choice)."""
    c = ref_colours(env, noise)
    b = (np.asarray(noise[pattern_key(env)]) < 0.5)[..., None]
    return np.where(b, c[:, None, None, 0, :], c[:, None, None, 1, :])


def ref_render(bg: np.ndarray, agent: np.ndarray, obj: np.ndarray | None) -> np.ndarray:
    image = bg
    if obj is not None:
        image = image * (1 - ref_weights(obj)[..., None])
    w = ref_weights(agent)[..., None]
    return image * (1 - w) + 1.0 * w


def ref_observation(name: str, env, a, noise) -> np.ndarray:
    agent, obj = ref_dynamics(name, a, noise["xi"])
    if not SPEC[name].image:
        c = CENTRES[np.asarray(noise["room"])[:, -1]]
        return np.concatenate([c + agent, c + obj], axis=1)
    return ref_render(ref_background(env, noise), agent, obj).reshape(a.shape[0], -1)


def as_image(s_n) -> np.ndarray:
    return np.asarray(s_n, np.float64).reshape(-1, SIZE, SIZE, 3)


# --- sizes, declarations, registry ------------------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_declared_sizes_match_the_spec(name):
    env, s = get_environment(name), SPEC[name]
    assert env.name == name and env.description
    assert env.n_steps == 5
    assert env.primitive_dim == s.primitive_dim
    assert env.action_dim == 5 * s.primitive_dim
    assert env.obs_dim == s.obs_dim
    assert env.skill_dim == s.skill_dim
    assert env.truth_dim == s.truth_dim
    assert len(env.s0) == s.obs_dim
    assert len(env.truth_s0) == s.truth_dim
    assert env.image_shape == ((SIZE, SIZE, 3) if s.image else None)


@pytest.mark.parametrize("name", ALL)
def test_action_bounds_are_the_primitive_bounds_tiled_over_five_steps(name):
    env, s = get_environment(name), SPEC[name]
    low = [-s.step, -s.step] + ([-1.0] if s.primitive_dim == 3 else [])
    np.testing.assert_allclose(env.action_low, np.tile(low, 5), atol=ATOL)
    np.testing.assert_allclose(env.action_high, -np.tile(low, 5), atol=ATOL)


def test_four_rooms_pick_place_declares_step_noise_and_room_noise():
    noise = FOUR_ROOMS_PICK_PLACE.noise
    assert set(noise) == {"xi", "room"}
    assert tuple(noise["xi"].shape) == (5, 2) and noise["xi"].kind == "normal"
    assert tuple(noise["room"].shape) == (5,) and noise["room"].kind == "integers"
    assert noise["room"].high == 4


@pytest.mark.parametrize("name", IMAGES)
def test_image_tasks_declare_step_noise_pattern_and_two_colours(name):
    env = get_environment(name)
    assert len(env.noise) == 3
    assert tuple(env.noise["xi"].shape) == (5, 2) and env.noise["xi"].kind == "normal"
    assert pattern_key(env) != colours_key(env)  # each found exactly once, uniform


@pytest.mark.parametrize("name", ALL)
def test_sample_noise_has_the_declared_shapes_and_ranges(name):
    env = get_environment(name)
    noise = env.sample_noise(np.random.default_rng(0), 500)
    for key, spec in env.noise.items():
        assert noise[key].shape == (500, *spec.shape)
    assert abs(float(noise["xi"].std()) - 1.0) < 0.05
    if "room" in noise:
        assert np.issubdtype(noise["room"].dtype, np.integer)
        assert set(np.unique(noise["room"])) == {0, 1, 2, 3}
    if SPEC[name].image:
        for key in (pattern_key(env), colours_key(env)):
            assert noise[key].min() >= 0.0 and noise[key].max() < 1.0
            assert abs(float(noise[key].mean()) - 0.5) < 0.02


@pytest.mark.parametrize("name", ALL)
def test_execute_returns_the_last_step_of_rollout_with_spec_shapes(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(1)
    a, noise = random_actions(name, rng, BATCH), env.sample_noise(rng, BATCH)
    observations, truths = env.rollout(to_xp(a), to_xp(noise))
    assert observations.shape == (BATCH, 5, env.obs_dim)
    assert truths.shape == (BATCH, 5, env.truth_dim)
    s_n, truth = env.execute(to_xp(a), to_xp(noise))
    assert s_n.shape == (BATCH, env.obs_dim) and truth.shape == (BATCH, env.truth_dim)
    np.testing.assert_array_equal(np.asarray(s_n), np.asarray(observations)[:, -1])
    np.testing.assert_array_equal(np.asarray(truth), np.asarray(truths)[:, -1])


def test_registry_holds_the_three_new_environments():
    assert {"four-rooms-pick-place", "qr-nav", "qr-pick-place"} <= set(names())
    assert get_environment("four-rooms-pick-place") is FOUR_ROOMS_PICK_PLACE
    assert get_environment("qr-nav") is QR_NAV
    assert get_environment("qr-pick-place") is QR_PICK_PLACE


# --- start state ----------------------------------------------------------------------------------


def test_four_rooms_pick_place_starts_in_room_zero_with_the_object_beside_the_agent():
    np.testing.assert_allclose(FOUR_ROOMS_PICK_PLACE.s0, (-0.5, -0.5, -0.4, -0.5), atol=ATOL)
    np.testing.assert_allclose(FOUR_ROOMS_PICK_PLACE.truth_s0, (0.0, 0.0, 0.1, 0.0), atol=ATOL)


def test_qr_nav_start_observation_is_the_agent_at_the_origin_on_the_0_4_background():
    image = np.asarray(QR_NAV.s0).reshape(SIZE, SIZE, 3)
    expected = np.full((SIZE, SIZE, 3), 0.4)
    expected[6, 6] = 1.0  # p = (0, 0) -> g = (6, 6)
    np.testing.assert_allclose(image, expected, atol=ATOL)
    assert QR_NAV.truth_s0 == (0.0, 0.0)


def test_qr_pick_place_start_observation_is_the_start_scene_on_the_0_4_background():
    image = np.asarray(QR_PICK_PLACE.s0).reshape(SIZE, SIZE, 3)
    expected = np.full((SIZE, SIZE, 3), 0.4)
    expected[6, 6] = 1.0  # agent at the origin
    expected[6, 7] = 0.4 * (1 - 0.8)  # object q = (0.2, 0): g = (7.2, 6), weights 0.8 and 0.2
    expected[6, 8] = 0.4 * (1 - 0.2)
    np.testing.assert_allclose(image, expected, atol=ATOL)
    np.testing.assert_allclose(QR_PICK_PLACE.truth_s0, (0.0, 0.0, 0.2, 0.0), atol=ATOL)


@pytest.mark.parametrize("name", IMAGES)
def test_image_s0_is_zero_actions_and_zero_noise_executed_on_the_mean_colours(name, to_xp):
    env = get_environment(name)
    noise = quiet_noise(env, 2)
    noise[colours_key(env)] = np.full((2, 2, 3), 0.5, np.float32)  # 0.1 + 0.6 * 0.5 = 0.4
    s_n, truth = run(env, to_xp, np.zeros((2, env.action_dim), np.float32), noise)
    np.testing.assert_allclose(s_n, np.tile(env.s0, (2, 1)), atol=ATOL)
    np.testing.assert_allclose(truth, np.tile(env.truth_s0, (2, 1)), atol=ATOL)


# --- bounds and clipping --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_primitive_actions_beyond_bounds_behave_exactly_like_the_bounds(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(2)
    a, noise = random_actions(name, rng, BATCH, factor=4.0), env.sample_noise(rng, BATCH)
    clipped = np.clip(a, env.action_low, env.action_high)
    assert not np.array_equal(a, clipped)
    s_wide, t_wide = run(env, to_xp, a, noise)
    s_clip, t_clip = run(env, to_xp, clipped, noise)
    np.testing.assert_array_equal(s_wide, s_clip)
    np.testing.assert_array_equal(t_wide, t_clip)


@pytest.mark.parametrize("name", ALL)
def test_positions_never_leave_the_arena_for_huge_actions_and_noise(name, to_xp):
    env, s = get_environment(name), SPEC[name]
    rng = np.random.default_rng(3)
    a, noise = random_actions(name, rng, BATCH, factor=50.0), env.sample_noise(rng, BATCH)
    noise["xi"] = noise["xi"] * 500.0  # 1.5 per step, far beyond every bound
    _, truths = env.rollout(to_xp(a), to_xp(noise))
    truths = np.asarray(truths)
    assert truths.min() >= -s.arena - ATOL and truths.max() <= s.arena + ATOL
    assert np.isclose(truths, s.arena).any() and np.isclose(truths, -s.arena).any()


@pytest.mark.parametrize("name", ALL)
def test_final_state_matches_the_reference_dynamics_on_random_actions(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(4)
    a, noise = random_actions(name, rng, BATCH, factor=1.5), env.sample_noise(rng, BATCH)
    noise["xi"] = noise["xi"] * 10.0  # visible noise, still far from any carry boundary
    _, truth = run(env, to_xp, a, noise)
    np.testing.assert_allclose(truth, ref_truth(name, a, noise), atol=1e-5)


# --- the carry rule -------------------------------------------------------------------------------

# Scenarios in units of the object's start distance: 1 unit = 0.1 (four rooms) or 0.2 (QR), so
# the reach radius is 1.5 units and a full step 2 units in both tasks; walls differ and are kept
# out of these scenarios.
UNIT = {"four-rooms-pick-place": 0.1, "qr-pick-place": 0.2}


@pytest.mark.parametrize("name", PICK_PLACE)
def test_closed_grip_within_reach_carries_by_the_actual_noisy_displacement(name, to_xp):
    env, k = get_environment(name), UNIT[name]
    moves = [(k, -0.5 * k), (-2 * k, 2 * k), (0, 0), (0, 0), (0, 0)]
    a = plan(name, moves, grips=[0.7, -1, -1, -1, -1])
    noise = quiet_noise(env, 1)
    noise["xi"][0, 0] = (2.0, -3.0)
    _, truth = run(env, to_xp, a, noise)
    first = np.array([k, -0.5 * k]) + SIGMA * np.array([2.0, -3.0])
    agent = first + np.array([-2 * k, 2 * k])
    obj = np.array([k, 0.0]) + first  # carried on step 1 only
    np.testing.assert_allclose(truth[0], [*agent, *obj], atol=ATOL)


@pytest.mark.parametrize("name", PICK_PLACE)
@pytest.mark.parametrize("grip", [0.0, -1e-3, -0.5, -1.0, -7.0])
def test_open_grip_leaves_the_object_where_it_is(name, grip, to_xp):
    env, k = get_environment(name), UNIT[name]
    moves = [(k, 0), (k, 0), (-2 * k, k), (0, -k), (0.5 * k, 0)]
    _, truth = run(env, to_xp, plan(name, moves, grips=[grip] * 5), quiet_noise(env, 1))
    np.testing.assert_allclose(truth[0], [0.5 * k, 0, k, 0], atol=ATOL)


@pytest.mark.parametrize("name", PICK_PLACE)
def test_object_beyond_the_reach_radius_stays_despite_a_closed_grip(name, to_xp):
    env, k = get_environment(name), UNIT[name]
    # step 1 (open): agent to (-1.5 u, 0.5 u), distance hypot(2.5, 0.5) u > 1.5 u; then closed
    moves = [(-1.5 * k, 0.5 * k), (0, 2 * k), (0, -k), (-k, 0), (0, -k)]
    grips = [-1, 1, 1, 1, 1]
    _, truth = run(env, to_xp, plan(name, moves, grips), quiet_noise(env, 1))
    np.testing.assert_allclose(truth[0], [-2.5 * k, 0.5 * k, k, 0], atol=ATOL)


@pytest.mark.parametrize("name", PICK_PLACE)
def test_reach_is_judged_before_the_move(name, to_xp):
    env, k = get_environment(name), UNIT[name]
    noise = quiet_noise(env, 2)
    # within reach before, out of reach after the agent's move: carried (ends at -1 u)
    leave = plan(name, [(-2 * k, 0), (0, 0), (0, 0), (0, 0), (0, 0)], [1, -1, -1, -1, -1])
    # out of reach before (2 u), on the object after: not carried; carried on the next step
    arrive = plan(name, [(-k, 0), (2 * k, 0), (k, 0), (0, 0), (0, 0)], [-1, 1, 1, -1, -1])
    _, truth = run(env, to_xp, np.concatenate([leave, arrive]), noise)
    np.testing.assert_allclose(truth[0], [-2 * k, 0, -k, 0], atol=ATOL)
    np.testing.assert_allclose(truth[1], [2 * k, 0, 2 * k, 0], atol=ATOL)


@pytest.mark.parametrize("name", PICK_PLACE)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_distance_exactly_the_reach_radius_carries_and_just_beyond_does_not(
    name, dtype, backend, to_xp
):
    if backend == "jax" and dtype == np.float64:
        pytest.skip("JAX runs float32 without x64")
    env, s = get_environment(name), SPEC[name]
    obj_x, reach = dtype(s.obj0[0]), dtype(s.reach)
    beyond = np.nextafter(reach, dtype(1))
    rows = []
    for distance in (reach, beyond):
        dx = obj_x - distance  # exact (Sterbenz), so the agent ends exactly `distance` away
        assert obj_x - dx == distance and np.sqrt(np.square(distance)) == distance
        u = np.zeros((5, 3), dtype)
        u[:, 2] = -1
        u[0, 0] = dx  # step 1, open: agent to (dx, 0)
        u[1] = (0, dtype(0.5) * dtype(s.step), 1)  # step 2, closed: move along y
        rows.append(u.reshape(-1))
    a = np.stack(rows).astype(dtype)
    noise = quiet_noise(env, 2)
    truth = np.asarray(env.execute(to_xp(a), to_xp(noise))[1])
    dy = 0.5 * s.step
    np.testing.assert_allclose(truth[0], [rows[0][0], dy, s.obj0[0], dy], atol=ATOL)  # carried
    np.testing.assert_allclose(truth[1], [rows[1][0], dy, s.obj0[0], 0.0], atol=ATOL)  # left


@pytest.mark.parametrize("name", PICK_PLACE)
def test_carried_object_is_clipped_to_the_arena(name, to_xp):
    env, s = get_environment(name), SPEC[name]
    a = plan(name, [(s.step, 0)] * 5, grips=[1] * 5)  # push right with the object ahead
    _, truth = run(env, to_xp, a, quiet_noise(env, 1))
    np.testing.assert_allclose(truth[0], [s.arena, 0, s.arena, 0], atol=ATOL)


def test_carry_uses_the_wall_clipped_displacement_four_rooms_pick_place(to_xp):
    # agent 0.2 (obj 0.1, open) -> 0.4 (obj 0.3) -> x stays at the wall, y +0.1 (obj (0.3, 0.1));
    # moving the object by the commanded 0.2 would put it at the wall, 0.4.
    name = "four-rooms-pick-place"
    moves = [(0.2, 0), (0.2, 0), (0.2, 0.1), (0.2, 0), (0, 0)]
    a = plan(name, moves, grips=[-1, 1, 1, 1, -1])
    _, truth = run(get_environment(name), to_xp, a, quiet_noise(get_environment(name), 1))
    np.testing.assert_allclose(truth[0], [0.4, 0.1, 0.3, 0.1], atol=ATOL)


def test_carry_uses_the_border_clipped_displacement_qr_pick_place(to_xp):
    # agent 0.4 (obj 0.2, open) -> 0.8 (obj 0.6) -> border 1.0 moving 0.2 (obj (0.8, 0.2)) ->
    # at the border: displacement 0, object stays at 0.8 (commanded moves would give 1.0).
    name = "qr-pick-place"
    moves = [(0.4, 0), (0.4, 0), (0.4, 0.2), (0.4, 0), (0, 0)]
    a = plan(name, moves, grips=[-1, 1, 1, 1, -1])
    _, truth = run(get_environment(name), to_xp, a, quiet_noise(get_environment(name), 1))
    np.testing.assert_allclose(truth[0], [1.0, 0.2, 0.8, 0.2], atol=ATOL)


@pytest.mark.parametrize("name", PICK_PLACE)
def test_random_grips_both_carry_and_leave_and_match_the_reference(name, to_xp):
    env, s = get_environment(name), SPEC[name]
    rng = np.random.default_rng(5)
    a, noise = random_actions(name, rng, BATCH, factor=1.3), env.sample_noise(rng, BATCH)
    _, truth = run(env, to_xp, a, noise)
    np.testing.assert_allclose(truth, ref_truth(name, a, noise), atol=1e-5)
    moved = np.any(np.abs(truth[:, 2:] - s.obj0) > 1e-6, axis=1)
    assert 0.2 < moved.mean() < 0.95  # the scenario exercises both branches


# --- four-rooms-pick-place: relocation and noise ------------------------------------------------


def test_agent_and_object_are_relocated_to_the_same_room_at_every_step(to_xp):
    env = FOUR_ROOMS_PICK_PLACE
    rng = np.random.default_rng(6)
    a, noise = random_actions(env.name, rng, BATCH, factor=1.5), env.sample_noise(rng, BATCH)
    observations, truths = env.rollout(to_xp(a), to_xp(noise))
    observations, truths = np.asarray(observations), np.asarray(truths)
    centre = CENTRES[noise["room"]]
    np.testing.assert_allclose(observations[..., :2] - truths[..., :2], centre, atol=ATOL)
    np.testing.assert_allclose(observations[..., 2:] - truths[..., 2:], centre, atol=ATOL)
    s_n, _ = env.execute(to_xp(a), to_xp(noise))
    np.testing.assert_allclose(np.asarray(s_n), ref_observation(env.name, env, a, noise), atol=1e-5)


@pytest.mark.parametrize("room", [0, 1, 2, 3])
def test_room_index_maps_to_the_spec_centres_for_both_parts(room, to_xp):
    env = FOUR_ROOMS_PICK_PLACE
    noise = quiet_noise(env, 1)
    noise["room"][:] = room
    s_n, _ = run(env, to_xp, np.zeros((1, 15), np.float32), noise)
    np.testing.assert_allclose(s_n[0], [*CENTRES[room], *(CENTRES[room] + (0.1, 0))], atol=ATOL)


def test_the_shared_room_is_uniform_over_the_four_rooms():
    env = FOUR_ROOMS_PICK_PLACE
    rng = np.random.default_rng(7)
    n = 40_000
    a, noise = random_actions(env.name, rng, n, factor=1.5), env.sample_noise(rng, n)
    s_n, _ = env.execute(a, noise)
    # |offset| <= 0.4 < 0.5, so the quadrant of each part is its room.
    quadrant_a = (s_n[:, 0] > 0).astype(int) + 2 * (s_n[:, 1] > 0)
    quadrant_b = (s_n[:, 2] > 0).astype(int) + 2 * (s_n[:, 3] > 0)
    np.testing.assert_array_equal(quadrant_a, quadrant_b)
    counts = np.bincount(quadrant_a, minlength=4)
    chi2 = float(np.sum((counts - n / 4) ** 2 / (n / 4)))
    assert chi2 < 16.27, counts  # 99.9% quantile of chi-square with 3 degrees of freedom


def test_four_rooms_pick_place_truth_does_not_depend_on_the_room_noise(to_xp):
    env = FOUR_ROOMS_PICK_PLACE
    rng = np.random.default_rng(8)
    a, noise = random_actions(env.name, rng, BATCH), env.sample_noise(rng, BATCH)
    other = dict(noise, room=(noise["room"] + 1) % 4)
    s_a, t_a = run(env, to_xp, a, noise)
    s_b, t_b = run(env, to_xp, a, other)
    np.testing.assert_array_equal(t_a, t_b)
    assert not np.allclose(s_a, s_b)


def test_four_rooms_pick_place_final_offset_std_is_sigma_sqrt_five():
    env = FOUR_ROOMS_PICK_PLACE
    n = 40_000
    noise = env.sample_noise(np.random.default_rng(9), n)
    open_grip = np.tile(plan(env.name, [(0, 0)] * 5), (n, 1))
    closed_grip = np.tile(plan(env.name, [(0, 0)] * 5, grips=[1] * 5), (n, 1))
    _, truth = env.execute(open_grip, noise)
    np.testing.assert_allclose(truth[:, :2].std(axis=0), SIGMA * math.sqrt(5), rtol=0.03)
    np.testing.assert_allclose(truth[:, 2:], np.tile((0.1, 0.0), (n, 1)), atol=ATOL)
    _, held = env.execute(closed_grip, noise)  # the object follows the noise, 0.1 to the right
    np.testing.assert_allclose(held[:, 2:] - held[:, :2], np.tile((0.1, 0.0), (n, 1)), atol=1e-6)


@pytest.mark.parametrize("name", ALL)
def test_noise_moves_the_agent_by_0_003_xi_per_step(name, to_xp):
    env, s = get_environment(name), SPEC[name]
    noise = quiet_noise(env, 1)
    noise["xi"][0] = np.arange(10, dtype=np.float32).reshape(5, 2) - 4.5
    _, truth = run(env, to_xp, np.zeros((1, env.action_dim), np.float32), noise)
    expected = SIGMA * noise["xi"][0].sum(axis=0)
    np.testing.assert_allclose(truth[0, :2], expected, atol=ATOL)
    if s.obj0 is not None:
        np.testing.assert_allclose(truth[0, 2:], s.obj0, atol=ATOL)  # grip 0: never carried


# --- images: pixel order, bilinear weights, values ------------------------------------------------


def drive(name: str, targets) -> np.ndarray:
    """Actions that take the agent exactly to targets in {-1, -0.5, 0, 0.5, 1}^2 (grip open)."""
    rows = []
    for target in targets:
        moves = np.zeros((5, 2))
        for axis, p in enumerate(target):
            if abs(p) == 1.0:
                moves[:, axis] = math.copysign(0.4, p)  # 2.0 in total: clipped at the border
            elif abs(p) == 0.5:
                moves[:2, axis] = math.copysign(0.25, p)  # exact in binary floating point
            else:
                assert p == 0.0
        rows.append(plan(name, moves))
    return np.concatenate(rows)


@pytest.mark.parametrize("name", IMAGES)
@pytest.mark.parametrize(
    ("target", "pixel"),
    [
        ((-1.0, -1.0), (0, 0)),
        ((1.0, -1.0), (0, 12)),
        ((-1.0, 1.0), (12, 0)),
        ((1.0, 1.0), (12, 12)),
        ((0.5, -1.0), (0, 9)),
        ((-1.0, -0.5), (3, 0)),
    ],
)
def test_pixel_order_row_is_y_and_column_is_x_and_the_white_agent_is_exactly_one(
    name, target, pixel, to_xp
):
    env = get_environment(name)
    s_n, truth = run(env, to_xp, drive(name, [target]), quiet_noise(env, 1))
    np.testing.assert_array_equal(truth[0, :2], target)
    image = as_image(s_n)[0]
    lit = np.argwhere(np.all(image == 1.0, axis=-1))
    np.testing.assert_array_equal(lit, [pixel])
    flat = s_n[0].reshape(-1)  # row-major [row, col, channel]
    start = (pixel[0] * SIZE + pixel[1]) * 3
    np.testing.assert_array_equal(flat[start : start + 3], 1.0)


def test_on_exact_grid_points_one_pixel_has_weight_one_and_the_rest_is_background(to_xp):
    env = QR_NAV
    levels = (-1.0, -0.5, 0.0, 0.5, 1.0)
    targets = [(x, y) for x in levels for y in levels]
    noise = quiet_noise(env, len(targets), seed=10)
    s_n, truth = run(env, to_xp, drive(env.name, targets), noise)
    np.testing.assert_array_equal(truth, targets)
    image, bg = as_image(s_n), ref_background(env, noise)
    weights = (image - bg) / (1 - bg)
    for i, (x, y) in enumerate(targets):
        expected = np.zeros((SIZE, SIZE, 3))
        expected[round((y + 1) * 6), round((x + 1) * 6)] = 1.0
        np.testing.assert_allclose(weights[i], expected, atol=1e-6)  # one-hot: sums to one
        np.testing.assert_array_equal(image[i] == 1.0, expected == 1.0)  # white, exactly 1


def test_bilinear_weights_recovered_from_images_sum_to_one_including_the_edges(to_xp):
    env = QR_NAV
    rng = np.random.default_rng(11)
    batch = BATCH
    a = random_actions(env.name, rng, batch, factor=1.0)
    u = a.reshape(batch, 5, 2)
    u[:16, :, 0] = 0.4  # x pinned at the right edge, y free
    u[16:32, :, 1] = -0.4  # y pinned at the bottom edge (row 0), x free
    u[32:40] = 0.4  # the corner (1, 1)
    noise = env.sample_noise(rng, batch)
    s_n, truth = run(env, to_xp, u.reshape(batch, -1), noise)
    assert np.all(truth[:16, 0] == 1.0) and np.all(truth[16:32, 1] == -1.0)
    image, bg = as_image(s_n), ref_background(env, noise)
    weights = (image - bg) / (1 - bg)  # image = bg (1 - w) + w, bg <= 0.7
    np.testing.assert_allclose(weights[..., 1], weights[..., 0], atol=1e-5)
    np.testing.assert_allclose(weights[..., 2], weights[..., 0], atol=1e-5)
    # the 2 x 2 block around g holds all the weight, summing to one; every other pixel has none
    block = np.zeros((batch, SIZE, SIZE), bool)
    corner = np.minimum(np.floor((truth + 1) / 2 * (SIZE - 1)), SIZE - 2).astype(int)
    for i, (col, row) in enumerate(corner):
        block[i, row : row + 2, col : col + 2] = True
    w = weights[..., 0]
    np.testing.assert_allclose(np.where(block, w, 0).sum(axis=(1, 2)), 1.0, atol=1e-5)
    assert np.abs(w[~block]).max() < 1e-6
    assert w.min() >= -1e-6
    np.testing.assert_allclose(weights[..., 0], ref_weights(truth), atol=1e-5)


def test_bilinear_weight_function_sums_to_one_on_grid_points_edges_and_between():
    from environments.qr_code import bilinear_weights

    grid = -1 + np.arange(13) / 6
    xs = np.concatenate([grid, [-1.0, 1.0, 0.999999, -0.999999, 0.123, -0.777]])
    p = np.array([(x, y) for x in xs for y in xs], np.float32)
    w = np.asarray(bilinear_weights(p))[..., 0]
    assert w.shape == (len(p), SIZE, SIZE)
    np.testing.assert_allclose(w.sum(axis=(1, 2)), 1.0, atol=1e-6)
    assert w.min() >= 0.0
    np.testing.assert_allclose(w, ref_weights(p), atol=1e-5)
    corner = np.asarray(bilinear_weights(np.array([(1.0, 1.0), (-1.0, 1.0)], np.float32)))
    assert corner[0, 12, 12, 0] == 1.0 and corner[1, 12, 0, 0] == 1.0


@pytest.mark.parametrize("name", IMAGES)
def test_images_match_the_reference_renderer(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(12)
    a, noise = random_actions(name, rng, BATCH, factor=1.3), env.sample_noise(rng, BATCH)
    s_n, truth = run(env, to_xp, a, noise)
    np.testing.assert_allclose(truth, ref_truth(name, a, noise), atol=1e-5)
    np.testing.assert_allclose(s_n, ref_observation(name, env, a, noise), atol=IMG_ATOL)


@pytest.mark.parametrize("name", IMAGES)
def test_image_values_lie_in_zero_one(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(13)
    a, noise = random_actions(name, rng, BATCH, factor=3.0), env.sample_noise(rng, BATCH)
    noise["xi"] = noise["xi"] * 100.0
    noise[colours_key(env)] = np.where(rng.random((64, 2, 3)) < 0.5, 0.0, 0.9999999)
    noise[colours_key(env)] = noise[colours_key(env)].astype(np.float32)
    observations, _ = env.rollout(to_xp(a), to_xp(noise))
    observations = np.asarray(observations)
    assert observations.min() >= 0.0 and observations.max() <= 1.0
    assert np.isfinite(observations).all()


# --- images: the background -------------------------------------------------------------------


def away_from_sprites(name: str, truth: np.ndarray) -> np.ndarray:
    """Pixels ``[b, 13, 13]`` where neither the agent nor the object has any weight."""
    far = ref_weights(truth[:, :2]) == 0
    if SPEC[name].obj0 is not None:
        far &= ref_weights(truth[:, 2:]) == 0
    return far


@pytest.mark.parametrize("name", IMAGES)
def test_background_pixels_are_exactly_one_of_the_two_colours_in_0_1_to_0_7(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(14)
    a, noise = random_actions(name, rng, BATCH), env.sample_noise(rng, BATCH)
    s_n, truth = run(env, to_xp, a, noise)
    image, far = as_image(s_n), away_from_sprites(name, truth)
    c = ref_colours(env, noise)
    is_first = np.all(np.isclose(image, c[:, None, None, 0], atol=ATOL), axis=-1)
    is_second = np.all(np.isclose(image, c[:, None, None, 1], atol=ATOL), axis=-1)
    assert np.all((is_first | is_second)[far])
    assert image[far].min() >= 0.1 - ATOL and image[far].max() <= 0.7 + ATOL
    # B = 1 (first colour) where the pattern noise is below 0.5: a fair coin per pixel
    below = np.asarray(noise[pattern_key(env)]) < 0.5
    np.testing.assert_array_equal(is_first[far], below[far])
    fraction, count = is_first[far].mean(), far.sum()
    assert abs(fraction - 0.5) < 5 * math.sqrt(0.25 / count)


@pytest.mark.parametrize("name", IMAGES)
def test_colour_noise_maps_onto_0_1_to_0_7(name, to_xp):
    env = get_environment(name)
    noise = quiet_noise(env, 2)
    noise[pattern_key(env)][:] = 0.25  # every pixel the first colour
    noise[pattern_key(env)][1] = 0.75  # ... or, in skill 1, the second
    noise[colours_key(env)][:, 0] = (0.0, 0.5, 0.0)
    noise[colours_key(env)][:, 1] = (np.nextafter(np.float32(1), np.float32(0)), 0.25, 0.0)
    s_n, truth = run(env, to_xp, np.zeros((2, env.action_dim), np.float32), noise)
    image, far = as_image(s_n), away_from_sprites(name, truth)
    np.testing.assert_allclose(
        image[0][far[0]], np.tile((0.1, 0.4, 0.1), (far[0].sum(), 1)), atol=ATOL
    )
    np.testing.assert_allclose(
        image[1][far[1]], np.tile((0.7, 0.25, 0.1), (far[1].sum(), 1)), atol=ATOL
    )


@pytest.mark.parametrize("name", IMAGES)
def test_background_is_fresh_per_skill_and_independent_of_the_action(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(15)
    a = np.tile(random_actions(name, rng, 1), (BATCH, 1))  # the same action for every skill
    noise = env.sample_noise(rng, BATCH)
    other = env.sample_noise(rng, BATCH)
    other["xi"] = noise["xi"]
    s_1, t_1 = run(env, to_xp, a, noise)
    s_2, t_2 = run(env, to_xp, a, other)
    np.testing.assert_array_equal(t_1, t_2)  # the background noise does not move anything
    far = away_from_sprites(name, t_1)
    image_1, image_2 = as_image(s_1), as_image(s_2)
    for i in range(BATCH):
        assert not np.allclose(image_1[i][far[i]], image_2[i][far[i]])  # new noise, new code
        j = (i + 1) % BATCH
        both = far[i] & far[j]
        assert not np.allclose(image_1[i][both], image_1[j][both])  # one code per skill
    b = random_actions(name, rng, BATCH)  # another action, the same noise: the same background
    s_3, t_3 = run(env, to_xp, b, noise)
    both = far & away_from_sprites(name, t_3)
    np.testing.assert_array_equal(image_1[both], as_image(s_3)[both])


# --- qr-pick-place: the black object under the white agent ----------------------------------------


def test_object_is_black_where_its_weight_is_one_and_the_agent_is_drawn_on_top(to_xp):
    env, name = QR_PICK_PLACE, "qr-pick-place"
    # push the object into the border at (1, 0) (both clip exactly there after step 3), then
    # stay on it, or walk away with the grip open to (0.2, 0.8)
    push = [(0.4, 0), (0.4, 0), (0.4, 0)]
    stay = plan(name, [*push, (0, 0), (0, 0)], grips=[1, 1, 1, -1, -1])
    leave = plan(name, [*push, (-0.4, 0.4), (-0.4, 0.4)], grips=[1, 1, 1, -1, -1])
    noise = quiet_noise(env, 2, seed=16)
    s_n, truth = run(env, to_xp, np.concatenate([stay, leave]), noise)
    np.testing.assert_allclose(truth, [(1, 0, 1, 0), (0.2, 0.8, 1, 0)], atol=ATOL)
    image, bg = as_image(s_n), ref_background(env, noise)
    np.testing.assert_array_equal(image[0, 6, 12], 1.0)  # the white agent on top of the object
    mask = np.ones((SIZE, SIZE), bool)
    mask[6, 12] = False
    np.testing.assert_allclose(image[0][mask], bg[0][mask], atol=ATOL)
    np.testing.assert_array_equal(image[1, 6, 12], 0.0)  # the object alone: black
    np.testing.assert_allclose(image[1], ref_render(bg, truth[:, :2], truth[:, 2:])[1], atol=1e-5)


def test_object_with_fractional_weights_darkens_the_background(to_xp):
    env = QR_PICK_PLACE
    noise = quiet_noise(env, 1, seed=17)
    s_n, _ = run(env, to_xp, np.zeros((1, 15), np.float32), noise)
    image, bg = as_image(s_n)[0], ref_background(env, noise)[0]
    # q = (0.2, 0): g = (7.2, 6): weight 0.8 on column 7 and 0.2 on column 8 of row 6
    np.testing.assert_allclose(image[6, 7], 0.2 * bg[6, 7], atol=ATOL)
    np.testing.assert_allclose(image[6, 8], 0.8 * bg[6, 8], atol=ATOL)
    np.testing.assert_array_equal(image[6, 6], 1.0)


# --- determinism, backends, dtypes, validation --------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_jitted_jax_agrees_with_numpy_for_the_same_noise(name):
    env = get_environment(name)
    rng = np.random.default_rng(18)
    a, noise = random_actions(name, rng, BATCH, factor=1.3), env.sample_noise(rng, BATCH)
    s_np, t_np = env.execute(a, noise)
    s_jit, t_jit = jax.jit(env.execute)(
        jnp.asarray(a), {k: jnp.asarray(v) for k, v in noise.items()}
    )
    assert isinstance(s_jit, jax.Array)
    np.testing.assert_allclose(np.asarray(s_jit), s_np, atol=IMG_ATOL)
    np.testing.assert_allclose(np.asarray(t_jit), t_np, atol=1e-5)


@pytest.mark.parametrize("name", ALL)
def test_same_noise_gives_identical_observations(name, to_xp):
    env = get_environment(name)
    rng = np.random.default_rng(19)
    a, noise = random_actions(name, rng, BATCH), env.sample_noise(rng, BATCH)
    first, second = run(env, to_xp, a, noise), run(env, to_xp, a, noise)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", ALL)
def test_execute_keeps_the_float_dtype_of_the_actions(name):
    env = get_environment(name)
    noise = quiet_noise(env, 2)
    for dtype in (np.float32, np.float64):
        s_n, truth = env.execute(np.zeros((2, env.action_dim), dtype), noise)
        assert s_n.dtype == truth.dtype == dtype


@pytest.mark.parametrize("name", ALL)
def test_validate_actions_rejects_non_finite_and_misshapen_actions_naming_the_environment(name):
    env = get_environment(name)
    a = np.zeros((3, env.action_dim), np.float32)
    a[2, -1] = np.nan
    with pytest.raises(NonFiniteActionError, match=name):
        env.validate_actions(a)
    with pytest.raises(ValueError, match=name):
        env.validate_actions(np.zeros((3, env.action_dim + 1), np.float32))
