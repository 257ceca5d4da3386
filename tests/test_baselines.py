"""The baselines (``opeb train --algo eb|vic|gcrl``): the policy gradient, training, counting,
checkpoints that ``opeb eval`` and ``opeb viz`` read, resume, and the backend and algo checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config
from opeb_cli.skillset import Skillset

jax = pytest.importorskip("jax")
jnp = jax.numpy

# Small enough that each baseline's update compiles and runs in seconds.
SMALL = {
    "vic": ["--set", "vic.skills_per_update=32", "--set", "vic.posterior_steps=3"],
    "gcrl": ["--set", "gcrl.skills_per_update=32", "--set", "gcrl.vae_steps=2"],
    "eb": [
        "--set", "eb.skills_per_candidate=4", "--set", "eb.shared_skills=32",
        "--set", "eb.shared_steps=2", "--set", "eb.candidate_steps=1",
    ],
}  # fmt: skip
QUIET = ["--set", "logging.quick_eval_every=1000", "--set", "logging.log_every=1"]


def train_args(algo: str, out: Path, updates: int, env: str = "four-rooms") -> list[str]:
    return [
        "train", "--preset", "smoke", "--env", env, "--algo", algo, "--out", str(out),
        "--set", f"budget.updates={updates}", *SMALL[algo], *QUIET,
    ]  # fmt: skip


def expected_skills(config: Config, updates: int) -> int:
    """The skills a baseline must have executed: its first batch, then each update's."""
    if config.algo == "vic":
        return config.vic.skills_per_update * (1 + 2 * updates)
    if config.algo == "gcrl":
        return 2 * config.gcrl.skills_per_update * updates  # states need no first batch
    from backends.core import count_parameters
    from environments import get_environment
    from opeb_cli.config import policy_sizes_of

    copies = count_parameters(policy_sizes_of(config, get_environment(config.env))) + 1
    eb = config.eb
    return eb.shared_skills * (1 + updates) + updates * copies * 2 * eb.skills_per_candidate


def test_policy_gradient_points_up_the_expected_reward() -> None:
    """On a reward with a known gradient the antithetic estimate agrees with it."""
    from backends.jax.baselines import common
    from environments import get_environment

    env = get_environment("four-rooms")
    config = Config.model_validate({"policy": {"hidden": [8]}})
    policy = common.Policy.of(config, env)
    theta = policy.init(jax.random.PRNGKey(0), 1.0)
    z = jax.random.uniform(jax.random.PRNGKey(1), (1024, 2)) - 0.5
    target = jnp.linspace(-0.1, 0.1, env.action_dim)

    def reward(a):
        return -jnp.sum((a - target) ** 2, axis=-1)

    sigma = 0.05
    batch = common.explore(policy, theta, z, sigma, jax.random.PRNGKey(2))
    estimate = common.policy_gradient(
        policy, theta, z, batch, reward(batch.a_plus), reward(batch.a_minus), sigma
    )
    true = jax.grad(lambda th: jnp.mean(reward(policy.actions(th, z))))(theta)
    cosine = jnp.dot(estimate, true) / (jnp.linalg.norm(estimate) * jnp.linalg.norm(true))
    assert float(cosine) > 0.9
    flipped = common.policy_gradient(
        policy, theta, z, batch, reward(batch.a_minus), reward(batch.a_plus), sigma
    )
    assert float(jnp.dot(flipped, true)) < 0


def test_greedy_actions_match_what_the_evaluation_runs(make_checkpoint) -> None:
    from backends.jax.baselines import common

    skillset = Skillset.from_checkpoint(load_checkpoint(make_checkpoint()))
    policy = common.Policy.of(skillset.config, skillset.env)
    z = np.random.default_rng(0).uniform(-0.5, 0.5, (64, 2)).astype(np.float32)
    mine = np.asarray(policy.actions(jnp.asarray(skillset.theta), jnp.asarray(z)))
    np.testing.assert_allclose(mine, skillset.actions(z), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["vic", "gcrl", "eb"])
def test_baseline_trains_counts_its_rollouts_and_is_evaluated(
    algo: str, runner, tmp_path: Path, short_fits
) -> None:
    out = tmp_path / algo
    result = runner.invoke(app, train_args(algo, out, 3))
    assert result.exit_code == 0, result.output
    checkpoint = load_checkpoint(out)
    assert checkpoint.meta["algo"] == algo
    config = Config.model_validate(checkpoint.config)
    assert config.algo == algo
    counters = checkpoint.counters
    assert counters["updates"] == 3
    assert counters["skills_executed"] == expected_skills(config, 3)
    assert counters["primitive_steps"] == 5 * counters["skills_executed"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["updates"] for row in rows] == [1, 2, 3]
    assert all(np.isfinite(row["reward"]) for row in rows)

    evaluated = runner.invoke(app, ["eval", str(out), "--samples", "400", "--json"])
    assert evaluated.exit_code == 0, evaluated.output
    report = json.loads(evaluated.stdout)  # progress lines go to stderr
    assert report["skills_executed"] == counters["skills_executed"]
    assert report["primitive_steps"] == counters["primitive_steps"]
    assert np.isfinite(report["nats"])


def test_vic_checkpoint_decodes_through_its_posterior_and_gcrl_leaves_it_out(
    runner, tmp_path: Path
) -> None:
    rng = np.random.default_rng(0)
    for algo, decodes in (("vic", True), ("gcrl", False)):
        out = tmp_path / algo
        assert runner.invoke(app, train_args(algo, out, 1)).exit_code == 0
        skillset = Skillset.from_checkpoint(load_checkpoint(out))
        s_n = rng.normal(0, 0.3, (5, skillset.env.obs_dim)).astype(np.float32)
        decoded = skillset.decode_states(s_n, rng)
        assert decoded.shape == (5, skillset.env.skill_dim)
        assert np.isfinite(decoded).all() == decodes
        assert np.isnan(skillset.decode_actions(skillset.actions(decoded * 0), rng)).all()


@pytest.mark.slow
@pytest.mark.long
def test_rig_learns_a_vae_on_the_image_task(runner, tmp_path: Path) -> None:
    out = tmp_path / "rig"
    result = runner.invoke(app, train_args("gcrl", out, 2, env="qr-nav"))
    assert result.exit_code == 0, result.output
    checkpoint = load_checkpoint(out)
    assert any(name.startswith("state.vae.pixels.") for name in checkpoint.arrays)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(row["vae_reconstruction"]) for row in rows)
    assert Skillset.from_checkpoint(checkpoint).side == pytest.approx(2.0)


def test_a_resumed_baseline_ends_where_the_uninterrupted_one_does(runner, tmp_path: Path) -> None:
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert runner.invoke(app, train_args("vic", straight, 4)).exit_code == 0
    assert runner.invoke(app, train_args("vic", resumed, 2)).exit_code == 0
    result = runner.invoke(app, ["train", "--resume", str(resumed), "--set", "budget.updates=4"])
    assert result.exit_code == 0, result.output
    a, b = load_checkpoint(straight), load_checkpoint(resumed)
    assert a.counters["skills_executed"] == b.counters["skills_executed"]
    for name in ("policy.theta", "reward.posterior.0.weight", "state.rng_key"):
        np.testing.assert_array_equal(a.arrays[name], b.arrays[name])


def test_resume_refuses_another_algo_and_torch_refuses_baselines(runner, tmp_path: Path) -> None:
    out = tmp_path / "vic"
    assert runner.invoke(app, train_args("vic", out, 1)).exit_code == 0
    for args in (
        ["train", "--resume", str(out), "--algo", "opeb", "--set", "budget.updates=2"],
        ["train", "--resume", str(out), "--set", "algo=gcrl", "--set", "budget.updates=2"],
        ["train", "--resume", str(out), "--backend", "torch", "--set", "budget.updates=2"],
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert result.output.count("\n") == 1 and "algo" in result.output
    fresh = tmp_path / "torch"
    result = runner.invoke(app, ["train", "--preset", "smoke", "--algo", "eb", "--backend",
                                 "torch", "--out", str(fresh)])  # fmt: skip
    assert result.exit_code == 2
    assert "JAX backend only" in result.output and not fresh.exists()
    result = runner.invoke(app, ["train", "--algo", "dqn", "--out", str(fresh)])
    assert result.exit_code == 2 and "algo" in result.output and not fresh.exists()


def test_every_preset_builds_every_baseline() -> None:
    import presets
    from backends.jax.baselines import BASELINES, make_algorithm
    from opeb_cli.resolve import resolve_config

    for preset in presets.names():
        if presets.load(preset).get("estimator") == "paper":
            continue  # OPEB's own estimator: a baseline refuses it (test_paper_estimator_cli)
        for algo in BASELINES:
            config = resolve_config(None, preset, None, [], None, "jax", algo)
            algorithm = make_algorithm(config)
            assert algorithm.skills_per_update > 0 and algorithm.n_theta > 0
