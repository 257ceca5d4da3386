"""The torch learner end to end: every environment, both estimators, the checkpoint layout.

The learner's numbers are checked against JAX in ``test_parity.py``; here: that it runs on every
registered environment, counts what it executes, writes arrays that the NumPy skillset reads
back into the same policy, and that the compiled steps compute what the eager ones do.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import environments  # noqa: E402
import presets  # noqa: E402
from backends.torch import draws as draw_lib  # noqa: E402
from backends.torch import learner as torch_learner  # noqa: E402
from backends.torch import runtime  # noqa: E402
from backends.torch.state import State  # noqa: E402
from opeb_cli.checkpoint import Checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

STEP_METRICS = {
    "objective", "log_q_train", "kl_replay", "kl_critic_loss", "kl_critic_target", "reward",
    "h_z", "log_q", "kl_pred", "kl_penalty", "grad_norm_theta", "grad_log_side",
    "kl_onpolicy_measured", "kl_onpolicy_predicted", "skill_side", "updates_per_second",
}
PER_PARAMETER_METRICS = {
    "candidate_reward", "gradient_cosine_vs_pathwise", "critic_slope_snr_median",
}


def tiny_config(env: str, estimator: str) -> Config:
    raw = presets.load("smoke")
    raw.update(
        {
            "env": env,
            "estimator": estimator,
            "interaction": {"skills_per_phase": 16, "replay_capacity": 64},
            "policy": {"hidden": [4], "batch": 16, "steps_per_update": 2},
            "reward": {"inner_steps": 2, "batch": 16, "hidden": [16]},
            "per_parameter": {"inner_steps": 1, "batch": 4},
        }
    )
    return Config.model_validate(raw)


@pytest.mark.parametrize("estimator", ["pathwise", "per-parameter"])
@pytest.mark.parametrize("env_name", environments.names())
def test_every_environment_trains_and_writes_the_checkpoint_layout(
    env_name: str, estimator: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(runtime.COMPILE_VARIABLE, "0")
    config = tiny_config(env_name, estimator)
    learner = torch_learner.Learner(config)
    before = learner.arrays()["policy.theta"]
    for _ in range(2):
        metrics = learner.step()
    expected = STEP_METRICS | (PER_PARAMETER_METRICS if estimator == "per-parameter" else set())
    assert set(metrics) == expected
    assert all(np.isfinite(value) for value in metrics.values()), metrics
    per_phase = config.interaction.skills_per_phase
    assert learner.counters["skills_executed"] == 2 * per_phase
    assert learner.counters["primitive_steps"] == 2 * per_phase * learner.env.n_steps
    arrays = learner.arrays()
    assert not np.allclose(arrays["policy.theta"], before)
    skillset = Skillset.from_checkpoint(
        Checkpoint({"config": config.model_dump(mode="json")}, arrays)
    )
    z = skillset.sample_skills(np.random.default_rng(0), 32)
    with torch.no_grad():
        expected_actions = learner.problem.actions(learner.state.theta, torch.from_numpy(z))
    np.testing.assert_allclose(skillset.actions(z), expected_actions.numpy(), atol=1e-6)
    again = State.from_arrays(arrays).to_arrays()
    assert set(again) == {name for name in arrays if not name.startswith("state.")}
    for name, value in again.items():
        np.testing.assert_array_equal(value, arrays[name], err_msg=name)


def test_a_seed_makes_the_run_deterministic(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(runtime.COMPILE_VARIABLE, "0")
    runs = []
    for seed in (3, 3, 4):
        learner = torch_learner.Learner(tiny_config("four-rooms", "pathwise").model_copy(
            update={"seed": seed}
        ))
        learner.step()
        runs.append(learner.arrays()["policy.theta"])
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("OPEB_TEST_TORCH_COMPILE") != "1",
    reason="compiling the steps takes about a minute on a cold inductor cache; "
    "set OPEB_TEST_TORCH_COMPILE=1 (benchmarks/backends.py and training compile them too)",
)
def test_compiled_update_computes_what_the_eager_update_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    config = tiny_config("four-rooms", "pathwise")
    monkeypatch.setenv(runtime.COMPILE_VARIABLE, "0")
    learner = torch_learner.Learner(config)
    learner.interact()
    start = learner.arrays()
    draws = learner.estimator.draw(learner.generator, learner.state)
    results = []
    for compiled in ("0", "1"):
        monkeypatch.setenv(runtime.COMPILE_VARIABLE, compiled)
        state = State.from_arrays(start)
        estimator = torch_learner.make_estimator(learner.problem, config, state)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # no silent fallback to eager
            metrics = estimator.update(state, {k: dict(v) for k, v in draws.items()})
        results.append((state.to_arrays(), {k: float(v) for k, v in metrics.items()}))
    (eager, eager_metrics), (compiled_arrays, compiled_metrics) = results
    assert compiled_metrics.keys() == eager_metrics.keys()
    for name, value in eager_metrics.items():
        assert compiled_metrics[name] == pytest.approx(value, rel=1e-4, abs=1e-5), name
    for name, value in eager.items():
        np.testing.assert_allclose(compiled_arrays[name], value, rtol=1e-4, atol=1e-5)
    assert not np.allclose(compiled_arrays["policy.theta"], start["policy.theta"])


def test_draws_index_only_stored_transitions() -> None:
    config = tiny_config("four-rooms", "pathwise")
    learner = torch_learner.Learner(config)
    learner.interact()
    draws = draw_lib.reward_steps(
        learner.generator, learner.state.replay, (50,), 16, 2, 2, 3, 16, 0.5
    )
    assert draws["replay"].max() < learner.state.replay.size
    assert draws["kl_replay"].shape == (50, 3, 16)
    assert -0.5 <= float(draws["u"].min()) and float(draws["u"].max()) < 0.5


@pytest.mark.parametrize("estimator", ["pathwise", "per-parameter"])
def test_a_restored_learner_continues_exactly(
    estimator: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(runtime.COMPILE_VARIABLE, "0")
    config = tiny_config("four-rooms", estimator)
    straight = torch_learner.Learner(config)
    for _ in range(4):
        straight.step()
    first = torch_learner.Learner(config)
    for _ in range(2):
        first.step()
    arrays, counters = first.arrays(), dict(first.counters)
    assert {"state.rng_key", "state.policy_opt.schedule.count"} <= set(arrays)
    resumed = torch_learner.Learner(config)
    assert resumed.restore(arrays, counters) is None
    for _ in range(2):
        resumed.step()
    assert resumed.counters["updates"] == 4
    assert resumed.counters["skills_executed"] == straight.counters["skills_executed"]
    expected = straight.arrays()
    for name, value in resumed.arrays().items():
        np.testing.assert_array_equal(value, expected[name], err_msg=name)


def test_restore_refuses_a_checkpoint_without_the_learner_state() -> None:
    from opeb_cli.checkpoint import CheckpointError

    learner = torch_learner.Learner(tiny_config("four-rooms", "pathwise"))
    arrays = {k: v for k, v in learner.arrays().items() if not k.startswith("state.")}
    with pytest.raises(CheckpointError, match="can be evaluated but not resumed"):
        learner.restore(arrays, dict(learner.counters))
    arrays = learner.arrays()
    arrays["policy.theta"] = arrays["policy.theta"][:-1]
    with pytest.raises(CheckpointError, match="'policy.theta' is float32"):
        learner.restore(arrays, dict(learner.counters))
