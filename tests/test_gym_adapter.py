"""The Gymnasium adapter ``gym:ENV_ID``: start state, steps, terminal observations, errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import environments  # noqa: E402
from environments import EnvironmentSpecError, get_environment  # noqa: E402
from opeb_cli.app import app  # noqa: E402
from opeb_cli.resolve import ConfigError, resolve_config  # noqa: E402

MOUNTAIN_CAR = "gym:MountainCarContinuous-v0"


class Walk(gym.Env):
    """A point on a line: ``x += action + noise * N(0, 1)``; obs ``(x, steps)``; ends at ``stop``.

    ``wobbly`` starts somewhere new on every reset, whatever the seed.
    """

    def __init__(self, stop: int = 100, noise: float = 0.0, wobbly: bool = False) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.stop, self.noise, self.wobbly = stop, noise, wobbly
        self.state = np.zeros(2, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        start = np.random.default_rng().uniform() if self.wobbly else 0.25
        self.state = np.array([start, 0.0], np.float32)
        return self.state.copy(), {}

    def step(self, action):
        kick = self.noise * self.np_random.standard_normal()
        self.state = self.state + np.array([float(action[0]) + kick, 1.0], np.float32)
        return self.state.copy(), 0.0, bool(self.state[1] >= self.stop), False, {}


if "OpebTest/Walk-v0" not in gym.registry:
    gym.register(id="OpebTest/Walk-v0", entry_point=Walk)


@pytest.fixture(autouse=True)
def fresh_registry():
    environments._build.cache_clear()
    yield
    environments._build.cache_clear()


def run_plain(env_id: str, actions: np.ndarray, seed: int = 0) -> np.ndarray:
    """The reference: one plain Gymnasium environment per skill, stepped until the end."""
    out = []
    for skill in actions:
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        for action in skill:
            obs, _, terminated, truncated, _ = env.step(np.asarray([action], np.float32))
            if terminated or truncated:
                break
        out.append(obs)
    return np.asarray(out, np.float32)


def test_sizes_bounds_and_start_state_come_from_the_spaces_and_the_options() -> None:
    env = get_environment("gym:Pendulum-v1?n=3&skill_dim=1")
    assert (env.n_steps, env.primitive_dim, env.action_dim) == (3, 1, 3)
    assert (env.obs_dim, env.skill_dim, env.truth_dim) == (3, 1, 3)
    assert env.primitive_low == (-2.0,) and env.primitive_high == (2.0,)
    start, _ = gym.make("Pendulum-v1").reset(seed=0)
    np.testing.assert_array_equal(np.asarray(env.s0, np.float32), start)
    other, _ = gym.make("Pendulum-v1").reset(seed=1)
    seeded = get_environment("gym:Pendulum-v1?n=3&skill_dim=1&seed=1")
    np.testing.assert_array_equal(np.asarray(seeded.s0, np.float32), other)
    assert env.host_only and env.truth_bounds == ((-1.0, -1.0, -8.0), (1.0, 1.0, 8.0))


def test_s_n_is_the_observation_after_n_steps_of_the_skills_action() -> None:
    env = get_environment(f"{MOUNTAIN_CAR}?n=40")
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (5, 40)).astype(np.float32)
    s_n, truth = env.execute(a, env.sample_noise(rng, 5))
    np.testing.assert_allclose(s_n, run_plain("MountainCarContinuous-v0", a), atol=1e-6)
    np.testing.assert_array_equal(truth, s_n)
    assert not np.allclose(s_n, s_n[0])


def test_an_episode_that_ends_early_keeps_its_terminal_observation() -> None:
    env = get_environment("gym:OpebTest/Walk-v0?n=4&stop=2")
    a = np.full((3, 4), 0.5, np.float32)
    s_n, _ = env.execute(a, env.sample_noise(np.random.default_rng(0), 3))
    np.testing.assert_allclose(s_n, [[1.25, 2.0]] * 3)


def test_the_same_noise_gives_the_same_s_n_from_the_same_start() -> None:
    env = get_environment("gym:OpebTest/Walk-v0?n=4&noise=0.1")
    rng = np.random.default_rng(0)
    a = np.zeros((6, 4), np.float32)
    noise = env.sample_noise(rng, 6)
    first, _ = env.execute(a, noise)
    again, _ = env.execute(a, noise)
    other, _ = env.execute(a, env.sample_noise(rng, 6))
    np.testing.assert_array_equal(first, again)
    assert np.all(first[:, 0] != other[:, 0])
    assert np.all(first[:, 1] == 4.0) and len(np.unique(first[:, 0])) == 6


def test_batching_over_the_vector_environment_does_not_change_s_n() -> None:
    wide = get_environment("gym:OpebTest/Walk-v0?n=3&noise=0.1")
    narrow = get_environment("gym:OpebTest/Walk-v0?n=3&noise=0.1&envs=3")
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (8, 3)).astype(np.float32)
    noise = wide.sample_noise(rng, 8)
    np.testing.assert_array_equal(wide.execute(a, noise)[0], narrow.execute(a, noise)[0])


def test_action_noise_is_explicit_noise_on_each_primitive_action() -> None:
    env = get_environment("gym:OpebTest/Walk-v0?n=3&action_noise=0.5")
    assert env.noise["xi"].shape == (3, 1)
    noise = {"seed": np.zeros(2, np.int64), "xi": np.array([[[1.0]] * 3, [[-1.0]] * 3])}
    s_n, _ = env.execute(np.full((2, 3), 0.2, np.float32), noise)
    # 0.2 + 0.5 x 1 x xi per step (half-width 1), clipped to [-1, 1]: 0.7 and -0.3 per step
    np.testing.assert_allclose(s_n[:, 0], [0.25 + 3 * 0.7, 0.25 - 3 * 0.3], atol=1e-6)


def test_arrays_of_a_backend_come_back_as_that_backends_arrays() -> None:
    env = get_environment(f"{MOUNTAIN_CAR}?n=4")
    a = np.random.default_rng(2).uniform(-1, 1, (3, 4)).astype(np.float32)
    expected, _ = env.execute(a, {"seed": np.zeros(3, np.int32)})
    for framework in ("jax.numpy", "torch"):
        xp = pytest.importorskip(framework)
        s_n, _ = env.execute(xp.asarray(a), {"seed": xp.asarray(np.zeros(3, np.int32))})
        assert type(s_n) is type(xp.asarray(a))
        np.testing.assert_array_equal(np.asarray(s_n), expected)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("gym:OpebTest/Walk-v0?wobbly=true", "two resets with seed 0 gave different observations"),
        ("gym:CartPole-v1", "needs a flat Box action space, got Discrete"),
        ("gym:NoSuchTask-v0", "NoSuchTask"),
        (f"{MOUNTAIN_CAR}?n=0", "option n must be an integer >= 1"),
        (f"{MOUNTAIN_CAR}?action_noise=-1", "action_noise must be a number >= 0"),
        (f"{MOUNTAIN_CAR}?colour=red", "gymnasium.make refused"),
    ],
)
def test_environments_opeb_cannot_run_are_refused_clearly(spec: str, message: str) -> None:
    with pytest.raises(EnvironmentSpecError, match=message):
        get_environment(spec)


def test_nan_actions_are_refused_instead_of_stepped() -> None:
    env = get_environment(f"{MOUNTAIN_CAR}?n=2")
    with pytest.raises(environments.NonFiniteActionError):
        env.execute(np.array([[0.0, np.nan]], np.float32), {"seed": np.zeros(1, np.int64)})


def test_without_gymnasium_the_cli_says_which_pip_install(monkeypatch, runner, workdir) -> None:
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(EnvironmentSpecError, match="pip install 'gymnasium>=1.0'"):
        get_environment(MOUNTAIN_CAR)
    result = runner.invoke(app, ["train", "--env", MOUNTAIN_CAR])
    assert result.exit_code == 2
    assert "pip install" in result.output and len(result.output.strip().splitlines()) == 1
    assert not (workdir / "runs").exists()


def test_env_flag_finds_the_preset_that_names_it_and_keeps_its_options() -> None:
    config = resolve_config(MOUNTAIN_CAR, None, None, [], None, None)
    assert config.env == "gym:MountainCarContinuous-v0?n=60&skill_dim=2&action_noise=0.1"
    assert config.description.startswith("Gymnasium MountainCarContinuous-v0")
    shorter = resolve_config(f"{MOUNTAIN_CAR}?n=30", None, None, [], None, None)
    assert shorter.env == "gym:MountainCarContinuous-v0?n=30&skill_dim=2&action_noise=0.1"
    other = resolve_config("gym:Pendulum-v1?n=3", None, None, [], None, None)
    assert other.env == "gym:Pendulum-v1?n=3" and other.description == ""
    with pytest.raises(ConfigError, match="option skill_dim must be an integer"):
        resolve_config(f"{MOUNTAIN_CAR}?skill_dim=0", None, None, [], None, None)


def test_the_entropy_figure_frames_the_observation_space_axis_by_axis() -> None:
    from conftest import skillset_arrays

    from opeb_cli import plots
    from opeb_cli.config import Config
    from opeb_cli.skillset import Skillset

    config = Config.model_validate(
        {"env": f"{MOUNTAIN_CAR}?n=5", "policy": {"hidden": [8]}, "reward": {"hidden": [8]}}
    )
    arrays = skillset_arrays(config)
    skillset = Skillset(get_environment(config.env), config, arrays["policy.theta"], 1.0, arrays)
    terminal = plots.entropy_figure(skillset).axes[0]
    assert terminal.get_xlabel() == "position" and terminal.get_ylabel() == "velocity"
    x_low, x_high = terminal.get_xlim()
    y_low, y_high = terminal.get_ylim()
    assert x_low < -1.2 < 0.6 < x_high and x_high - x_low < 2.0
    assert y_low < -0.07 < 0.07 < y_high and y_high - y_low < 0.16
