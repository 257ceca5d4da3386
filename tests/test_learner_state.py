"""The JAX learner's full state in the checkpoint, and training stopped by non-finite values.

The state's names are part of the checkpoint format (a torch backend will read them), so they are
pinned here; a NaN injected into one parameter must stop training naming it and the update, keep
the last good ``run.ckpt`` and exit with code 1.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("jax")

import jax.numpy as jnp  # noqa: E402
from conftest import TINY_RUN  # noqa: E402

import presets  # noqa: E402
from backends.jax import pathwise  # noqa: E402
from backends.jax.learner import Learner, NonFiniteTrainingError  # noqa: E402
from backends.jax.state import arrays_to_state, leaf_names, state_to_arrays  # noqa: E402
from opeb_cli.app import app  # noqa: E402
from opeb_cli.checkpoint import RNG_KEY, CheckpointError, load_checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402

SKILLSET_NAMES = {
    "policy.theta",
    "skill_side.log_side",
    "reward.obs_mean",
    "reward.obs_std",
    *(
        f"reward.{net}.{layer}.{part}"
        for net in ("latent_model", "abstraction", "posterior", "kl_critic")
        for layer in range(3)
        for part in ("weight", "bias")
    ),
    *(f"replay.{name}" for name in ("s0", "a", "s_n", "size", "cursor")),
}


def smoke(**overrides) -> Config:
    return Config.model_validate({**presets.load("smoke"), **overrides})


@pytest.fixture(scope="module")
def learner() -> Learner:
    return Learner(smoke())


def test_checkpoint_names_of_the_pathwise_state_are_pinned(learner: Learner) -> None:
    arrays = learner.arrays()
    state = {name for name in arrays if name.startswith("state.")}
    assert set(arrays) - state == SKILLSET_NAMES  # the names skillset, eval and figures read
    for opt in ("policy_opt", "side_opt"):
        assert {f"state.{opt}.adam.{f}" for f in ("count", "mu", "nu")} <= state
        assert f"state.{opt}.schedule.count" in state
    assert arrays["state.policy_opt.adam.mu"].shape == arrays["policy.theta"].shape
    for net in ("latent_model", "abstraction", "posterior"):
        for moment in ("mu", "nu"):
            name = f"state.reward_opt.networks.adam.{moment}.{net}.2.bias"
            assert arrays[name].shape == arrays[f"reward.{net}.2.bias"].shape
    kl_moment = arrays["state.reward_opt.kl_critic.adam.nu.0.weight"]
    assert kl_moment.shape == arrays["reward.kl_critic.0.weight"].shape
    assert arrays["state.reward_opt.networks.adam.count"].dtype == np.int32
    assert arrays[RNG_KEY].dtype == np.uint32 and arrays[RNG_KEY].shape == (2,)
    assert len(state) == 1 + 8 + 1 + 2 * 18 + 1 + 2 * 6  # key, policy+side, networks, kl critic


def test_the_per_parameter_state_adds_its_inner_critics() -> None:
    config = smoke(estimator="per-parameter")
    names = set(Learner(config).arrays())
    extra = names - set(Learner(smoke()).arrays())
    assert extra == {"state.kappa"}


def test_state_round_trips_and_refuses_a_foreign_layout(learner: Learner) -> None:
    arrays = state_to_arrays(learner.state)
    restored = arrays_to_state(learner.state, arrays)
    assert leaf_names(restored) == leaf_names(learner.state)
    for name, value in state_to_arrays(restored).items():
        np.testing.assert_array_equal(value, arrays[name], err_msg=name)
    missing = {k: v for k, v in arrays.items() if k != "state.side_opt.adam.nu"}
    with pytest.raises(CheckpointError, match="lacks the learner-state array 'state.side_opt"):
        arrays_to_state(learner.state, missing)
    reshaped = {**arrays, "replay.a": np.zeros((7, 10), np.float32)}
    with pytest.raises(CheckpointError, match="'replay.a' is float32\\[7, 10\\]"):
        arrays_to_state(learner.state, reshaped)
    with pytest.raises(CheckpointError, match="'state.kappa', which this config"):
        arrays_to_state(learner.state, {**arrays, "state.kappa": np.zeros((251, 3), np.float32)})


def test_resume_of_a_checkpoint_without_the_learner_state(runner, make_checkpoint) -> None:
    path = make_checkpoint()  # skillset arrays only, as opeb wrote before resuming existed
    result = runner.invoke(app, ["train", "--resume", str(path), "--set", "budget.updates=9"])
    assert result.exit_code == 2, result.output
    assert "lacks the learner-state array" in result.stderr
    assert "can be evaluated but not resumed" in result.stderr


def test_non_finite_environment_output_stops_before_the_update() -> None:
    def broken_env(a, noise):
        return jnp.full((a.shape[0], 2), jnp.nan), jnp.zeros((a.shape[0], 2))

    fresh = Learner(smoke())
    fresh._execute = broken_env
    with pytest.raises(NonFiniteTrainingError, match="update 1: four-rooms returned non-finite"):
        fresh.step()
    assert fresh.counters["updates"] == 0


@pytest.mark.slow
def test_a_nan_parameter_stops_training_and_keeps_the_last_good_checkpoint(
    runner, tmp_path, monkeypatch
) -> None:
    real = pathwise.make_update

    def poisoned_make_update(problem, config):
        update, init_opt = real(problem, config)
        calls = []

        def update_then_poison(state, key):
            state, metrics = update(state, key)
            calls.append(1)
            if len(calls) == 11:  # update 11: its losses are fine, one weight is not
                nets = state["nets"]
                weight, bias = nets["posterior"][1]
                posterior = [nets["posterior"][0], (weight.at[0, 0].set(jnp.nan), bias)]
                state = {**state, "nets": {**nets, "posterior": [*posterior, nets["posterior"][2]]}}
            return state, metrics

        return update_then_poison, init_opt

    monkeypatch.setattr(pathwise, "make_update", poisoned_make_update)
    run = tmp_path / "run"
    result = runner.invoke(app, [*TINY_RUN, "--out", str(run)])
    assert result.exit_code == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert lines == [
        "error: training stopped: update 11: reward.posterior.1.weight became NaN or infinite; "
        f"the last good checkpoint is {run / 'run.ckpt'} (update 8)"
    ]
    checkpoint = load_checkpoint(run)
    assert checkpoint.counters["updates"] == 8
    for name, value in checkpoint.arrays.items():
        assert np.all(np.isfinite(value)), name
    recorded = [json.loads(line)["updates"] for line in (run / "metrics.jsonl").open()]
    assert recorded == [2, 4, 6, 8, 10]
