"""The torch backend against the JAX backend: the same numbers from the same inputs.

One update is a deterministic function of the learner state and its random inputs. JAX draws
those inputs from a key inside its jitted update; :func:`jax_pathwise_draws` and
:func:`jax_per_parameter_draws` draw the same arrays from the same key, following the key
schedule of ``backends/jax/pathwise.py`` and ``backends/jax/per_parameter.py`` (and JAX's own
``replay.sample`` for the replay indices), and hand them to the torch update. Both backends start
from the same arrays (the JAX learner's initial state and two interaction phases, through the
checkpoint layout); after two updates their metrics, skillset, reward networks and inner critics
must agree to float32 tolerance. The environments must give the same ``s_n`` for the same noise
on NumPy, JAX and torch arrays. A checkpoint the JAX learner wrote is evaluated and drawn with
torch.
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

jax = pytest.importorskip("jax")
torch = pytest.importorskip("torch")

import jax.numpy as jnp  # noqa: E402

import environments  # noqa: E402
import presets  # noqa: E402
from backends.jax import learner as jax_learner  # noqa: E402
from backends.jax import per_parameter as jax_per_parameter  # noqa: E402
from backends.jax import replay as jax_replay  # noqa: E402
from backends.torch import learner as torch_learner  # noqa: E402
from backends.torch import per_parameter as torch_per_parameter  # noqa: E402
from backends.torch.state import State  # noqa: E402
from opeb_cli.app import app  # noqa: E402
from opeb_cli.checkpoint import (  # noqa: E402
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from opeb_cli.config import Config  # noqa: E402

RTOL, ATOL = 2e-4, 2e-5


@pytest.fixture(autouse=True)
def eager_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compare the eager functions (the compiled ones are checked in test_torch_learner.py)."""
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")


def tiny_config(**overrides) -> Config:
    raw = presets.load("smoke")
    raw.update(
        {
            "budget": {"updates": 4},
            "interaction": {"skills_per_phase": 32, "replay_capacity": 48, "recent_fraction": 0.5},
            "policy": {"hidden": [4], "lr": 3e-3, "lr_final_fraction": 0.5, "steps_per_update": 2,
                       "batch": 16},
            "skill_side": {"learn": True, "lr": 1e-2},
            "reward": {"inner_steps": 4, "batch": 16, "kl_critics": 2, "hidden": [16, 16]},
            "per_parameter": {"inner_steps": 2, "batch": 8, "candidates": 2, "copy_lr": 1e-3},
        }
    )
    config = Config.model_validate(raw)
    return config.model_copy(update=overrides) if overrides else config


def with_section(config: Config, section: str, **values) -> Config:
    part = getattr(config, section).model_copy(update=values)
    return config.model_copy(update={section: part})


# --- the JAX update's random inputs, drawn from its key -------------------------------------


def replay_indices(learner, buffer: dict, key, shape: tuple[int, ...]):
    """The indices JAX's ``replay.sample`` picks: sample a buffer that stores its own indices."""
    capacity = buffer["a"].shape[0]
    numbered = {**buffer, "a": jnp.arange(capacity), "s_n": jnp.arange(capacity)}
    problem = learner.problem
    index, _ = jax_replay.sample(
        numbered, key, shape, problem.replay_recent, problem.replay_recent_fraction
    )
    return index


def reward_step_draws(learner, buffer: dict, key, batch: int, copies: int | None = None) -> dict:
    """``steps.reward_function_step``'s draws (with ``copies``: ``per_parameter.copy_step``'s)."""
    config, skill = learner.config, learner.env.skill_dim
    latent, members = config.reward.latent_dim, config.reward.kl_critics
    if copies is None:
        k_u, k_e, k_r, k_n, k_kr, k_kn = jax.random.split(key, 6)
        extra = {}
    else:
        k_eps, k_u, k_e, k_r, k_n, k_kr, k_kn = jax.random.split(key, 7)
        extra = {"eps": jax.random.normal(k_eps, (copies,))}
    return {
        "u": jax.random.uniform(k_u, (batch, skill)) - 0.5,
        "latent_noise": jax.random.normal(k_e, (batch, latent)),
        "replay": replay_indices(learner, buffer, k_r, (batch,)),
        "kl_noise": jax.random.normal(k_n, (batch, latent)),
        "kl_replay": replay_indices(learner, buffer, k_kr, (members, batch)),
        "kl_critic_noise": jax.random.normal(k_kn, (members, batch, latent)),
        **extra,
    }


def skill_draws(learner, key, batch: int) -> dict:
    k_u, k_e = jax.random.split(key)
    return {
        "u": jax.random.uniform(k_u, (batch, learner.env.skill_dim)) - 0.5,
        "latent_noise": jax.random.normal(k_e, (batch, learner.config.reward.latent_dim)),
    }


def stacked(rows: list[dict]) -> dict:
    return {name: jnp.stack([row[name] for row in rows]) for name in rows[0]}


def to_torch(tree):
    if isinstance(tree, dict):
        return {name: to_torch(value) for name, value in tree.items()}
    array = np.asarray(tree)
    return torch.from_numpy(array.astype(np.int64 if array.dtype.kind == "i" else np.float32))


@functools.cache
def jitted_draws(learner, kind: str, batch: int, candidates: int | None = None):
    """One step's draws as a jitted function of its key (of a stack of keys, for the copies)."""
    if kind == "skillset":
        return jax.jit(lambda key: skill_draws(learner, key, batch))
    one = functools.partial(reward_step_draws, learner, batch=batch, copies=candidates)
    if candidates is None:
        return jax.jit(lambda key, buffer: one(buffer, key))
    return jax.jit(jax.vmap(lambda key, buffer: one(buffer, key), in_axes=(0, None)))


def jax_pathwise_draws(learner, key) -> dict:
    """``pathwise.make_update``'s draws: per round, ``every`` reward steps then a skillset step."""
    config, buffer = learner.config, learner.state["replay"]
    rounds = min(config.policy.steps_per_update, config.reward.inner_steps)
    every = max(1, config.reward.inner_steps // rounds)
    reward_draws = jitted_draws(learner, "reward", config.reward.batch)
    skill = jitted_draws(learner, "skillset", config.policy.batch)
    reward, skills = [], []
    for round_key in jax.random.split(key, rounds):
        k_reward, k_skill = jax.random.split(round_key)
        reward.append(stacked([reward_draws(k, buffer) for k in jax.random.split(k_reward, every)]))
        skills.append(skill(k_skill))
    return to_torch({"reward": stacked(reward), "skillset": stacked(skills)})


def jax_per_parameter_draws(learner, key, n_copies: int) -> dict:
    """``per_parameter.make_update``'s draws: shared steps, copies' steps, two reward batches."""
    config, buffer, pp = learner.config, learner.state["replay"], learner.config.per_parameter
    reward_draws = jitted_draws(learner, "reward", config.reward.batch)
    copy_draws = jitted_draws(learner, "reward", pp.batch, pp.candidates)
    skill = jitted_draws(learner, "skillset", config.reward.batch)
    k_shared, k_copies, k_path, k_report = jax.random.split(key, 4)
    return to_torch({
        "shared": stacked([
            reward_draws(k, buffer)
            for k in jax.random.split(k_shared, config.reward.inner_steps)
        ]),
        "copies": stacked([
            copy_draws(jax.random.split(step_key, n_copies), buffer)
            for step_key in jax.random.split(k_copies, pp.inner_steps)
        ]),
        "pathwise": skill(k_path),
        "report": skill(k_report),
    })


# --- the comparison ------------------------------------------------------------------------


# Both with the replay KL's warm-up in Eq. 7 (its weight ramps over the updates compared);
# pathwise's Adam on theta with a first-moment decay other than its default. Each holds theta's
# gradient to a norm that binds on the second update compared, not the first (measured: 0.106
# then 0.143 for pathwise, 0.018 then 0.029 for per-parameter's estimate).
PATHWISE = with_section(
    with_section(tiny_config(), "policy", adam_beta1=0.8, max_grad_norm=0.12),
    "reward", kl_estimator="one-sample", kl_warmup_steps=12, kl_warmup_start=0.2,
)
PER_PARAMETER = with_section(
    with_section(
        tiny_config(estimator="per-parameter"), "policy", optimizer="sgd", max_grad_norm=0.02
    ),
    "reward", kl_critics=1, kl_warmup_steps=10, kl_warmup_start=0.3,
)
# An image task: the copies read the shared image encoders' features of the replay buffer (the
# pointwise one and, beside it, a keypoint encoder: reward.abstraction_keypoints).
PER_PARAMETER_IMAGE = with_section(
    PER_PARAMETER.model_copy(update={"env": "qr-nav"}), "reward", abstraction_keypoints=[4, 2]
)
CONFIGS = {
    "pathwise": PATHWISE,
    "per-parameter": PER_PARAMETER,
    "per-parameter-image": PER_PARAMETER_IMAGE,
}


@pytest.fixture(scope="module")
def jax_learners() -> dict:
    """One JAX learner per config (its jitted update compiles once), with two phases of replay.

    The two interaction phases run in torch from the JAX learner's initial parameters (the same
    replay for both backends, without compiling JAX's interaction functions).
    """
    learners = {}
    for label, config in CONFIGS.items():
        jl = jax_learner.Learner(config)
        tl = torch_learner.Learner(config)
        tl.state = State.from_arrays(jl.arrays())
        tl.interact()
        tl.interact()
        arrays = tl.arrays()
        replay = {name: jnp.asarray(arrays[f"replay.{name}"]) for name in jl.state["replay"]}
        stats = (jnp.asarray(arrays["reward.obs_mean"]), jnp.asarray(arrays["reward.obs_std"]))
        jl.state = {**jl.state, "replay": replay, "obs_stats": stats}
        learners[label] = (jl, jl.state)
    return learners


def twins(jax_learners: dict, estimator: str):
    """The JAX learner at its starting state, and a torch estimator on the same arrays."""
    jl, start = jax_learners[estimator]
    jl.state = start
    state = State.from_arrays(jl.arrays())
    problem = torch_learner.make_problem(jl.config, jl.env)
    return jl, state, torch_learner.make_estimator(problem, jl.config, state)


def full_arrays(state: State, estimator) -> dict:
    """The torch learner's checkpoint arrays: its state and its optimisers' (``state.*``)."""
    return {**state.to_arrays(), **estimator.state_arrays(state)}


def assert_close_arrays(jax_arrays: dict, torch_arrays: dict, skip: str | None = None) -> None:
    """Every array torch writes matches JAX's array of that name (but those naming ``skip``)."""
    shared = {name for name in jax_arrays if name != "state.rng_key"}
    assert shared <= set(torch_arrays), sorted(shared - set(torch_arrays))
    for name, value in torch_arrays.items():
        if name == "state.rng_key" or (skip is not None and skip in name):
            continue
        expected = jax_arrays[name]
        assert value.shape == expected.shape and value.dtype == expected.dtype, name
        np.testing.assert_allclose(value, expected, rtol=RTOL, atol=ATOL, err_msg=name)


# Ratios of differences of nearly equal numbers: the median over copies of |mean slope| / its
# standard error (slopes are antithetic finite differences), and a cosine of such slopes.
SENSITIVE = {"critic_slope_snr_median": 1e-2, "gradient_cosine_vs_pathwise": 1e-2}


def assert_close_metrics(jax_metrics: dict, torch_metrics: dict) -> None:
    assert set(jax_metrics) == set(torch_metrics)
    for name, expected in jax_metrics.items():
        np.testing.assert_allclose(
            float(torch_metrics[name]), float(expected), rtol=SENSITIVE.get(name, 1e-3),
            atol=1e-4, err_msg=name,
        )


def test_pathwise_updates_agree_with_jax(jax_learners) -> None:
    # Two KL critics (the ensemble's spread), the one-sample replay KL, a learned, decaying side.
    jl, state, estimator = twins(jax_learners, "pathwise")
    initial = state.to_arrays()
    weights = []
    for seed in (11, 12):
        key = jax.random.PRNGKey(seed)
        draws = jax_pathwise_draws(jl, key)
        jl.state, jax_metrics = jl.update(jl.state, key)
        torch_metrics = estimator.update(state, draws)
        assert_close_metrics(jax_metrics, torch_metrics)
        weights.append(float(torch_metrics["kl_weight"]))
    # 4 steps per update: the mean weight over steps 0-3, then 4-7, of 0.2 + 0.8 * step / 12.
    np.testing.assert_allclose(weights, [0.2 + 0.8 * 1.5 / 12, 0.2 + 0.8 * 5.5 / 12], rtol=1e-6)
    assert_close_arrays(jl.arrays(), full_arrays(state, estimator))
    for name in ("policy.theta", "skill_side.log_side", "reward.posterior.0.weight"):
        assert not np.allclose(state.to_arrays()[name], initial[name], atol=1e-4), name


@pytest.mark.parametrize(
    "name", ["per-parameter", pytest.param("per-parameter-image", marks=pytest.mark.long)]
)
def test_per_parameter_updates_agree_with_jax(jax_learners, name: str) -> None:
    # 71 copies (four-rooms; 55 on qr-nav, whose copies share the image encoder), 2 antithetic
    # pairs each, Adam fine-tuning of the copies, SGD on theta.
    jl, state, estimator = twins(jax_learners, name)
    initial = state.to_arrays()
    for seed in (21, 22) if name == "per-parameter" else (21,):  # one image update: its cost
        key = jax.random.PRNGKey(seed)
        draws = jax_per_parameter_draws(jl, key, estimator.n_copies)
        jl.state, jax_metrics = jl.update(jl.state, key)
        torch_metrics = estimator.update(state, draws)
        assert_close_metrics(jax_metrics, torch_metrics)
        np.testing.assert_allclose(
            estimator.kappa.numpy(), np.asarray(jl.state["kappa"]), rtol=RTOL, atol=ATOL
        )
    if name == "per-parameter":
        assert_close_arrays(jl.arrays(), full_arrays(state, estimator))
        return
    # The pointwise image encoder's parameters are compared through what they compute. Some of their
    # gradients are zero but for rounding (a bias of the last layer shifts a channel's map where
    # the ReLU is open, which the soft-argmax ignores), and Adam turns that rounding into steps
    # of a full learning rate (measured: 1e-3 on one bias). The features agree.
    assert_close_arrays(jl.arrays(), full_arrays(state, estimator), skip="abstraction_encoder")
    keypoints = "reward.abstraction_keypoints.0.weight"  # trained, not only carried along
    assert not np.allclose(state.to_arrays()[keypoints], initial[keypoints], atol=1e-5)
    jax_features = jax_per_parameter.copy_inputs(jl.problem, jl.state)[1]["s_n"]
    torch_features = torch_per_parameter.copy_inputs(estimator.problem, state)[0]
    # 2 x 4 pointwise coordinates, then 3 x 2 keypoint coordinates and peaks.
    assert torch_features.shape == (PER_PARAMETER_IMAGE.interaction.replay_capacity, 8 + 6)
    # The pointwise coordinates carry that rounding's steps (measured: up to 1.2e-4 on one
    # channel after one update); the keypoint encoder's outputs agree to float32 tolerance.
    torch_features, jax_features = torch_features.numpy(), np.asarray(jax_features)
    np.testing.assert_allclose(torch_features[:, :8], jax_features[:, :8], atol=3e-4)
    np.testing.assert_allclose(torch_features[:, 8:], jax_features[:, 8:], atol=2e-5)


def test_the_parity_check_notices_a_different_draw(jax_learners) -> None:
    """Guard against a vacuous comparison: other skills give other parameters."""
    jl, state, estimator = twins(jax_learners, "pathwise")
    key = jax.random.PRNGKey(11)
    draws = jax_pathwise_draws(jl, key)
    draws["skillset"]["u"] = torch.flip(draws["skillset"]["u"], dims=(1,))
    jl.state, _ = jl.update(jl.state, key)
    estimator.update(state, draws)
    with pytest.raises(AssertionError):
        assert_close_arrays(jl.arrays(), full_arrays(state, estimator))


RESUME_COUNTERS = {
    "updates": 1, "skills_executed": 64, "primitive_steps": 320, "train_seconds": 2.0,
}


def update_draws(jl, estimator: str, key, torch_estimator) -> dict:
    """The random inputs the JAX update of ``estimator`` draws from ``key``, for torch."""
    if estimator == "pathwise":
        return jax_pathwise_draws(jl, key)
    return jax_per_parameter_draws(jl, key, torch_estimator.n_copies)


def assert_restored(learner, arrays: dict) -> None:
    """``learner`` (either backend) holds ``arrays`` and the counters it was restored with."""
    restored = learner.arrays()
    assert set(restored) == set(arrays)
    for name, value in arrays.items():
        if name != "state.rng_key":
            np.testing.assert_array_equal(restored[name], value, err_msg=name)
    assert learner.counters["updates"] == 1 and learner.counters["train_seconds"] == 2.0


@pytest.mark.parametrize("estimator", ["pathwise", "per-parameter"])
def test_a_jax_run_resumes_under_torch_and_its_next_update_agrees(
    jax_learners, estimator: str
) -> None:
    """Parameters, replay, optimiser moments and counts, inner critics and counters carry over."""
    jl, start = jax_learners[estimator]
    jl.state, _ = jl.update(start, jax.random.PRNGKey(31))
    arrays = jl.arrays()
    tl = torch_learner.Learner(jl.config)
    note = tl.restore(arrays, RESUME_COUNTERS)
    assert note is not None and "reseeded" in note
    assert_restored(tl, arrays)
    key = jax.random.PRNGKey(32)
    draws = update_draws(jl, estimator, key, tl.estimator)
    jl.state, jax_metrics = jl.update(jl.state, key)
    assert_close_metrics(jax_metrics, tl.estimator.update(tl.state, draws))
    assert_close_arrays(jl.arrays(), {
        name: value for name, value in tl.arrays().items() if name != "state.rng_key"
    })


@pytest.mark.parametrize("estimator", ["pathwise", "per-parameter"])
def test_a_torch_run_resumes_under_jax_and_its_next_update_agrees(
    jax_learners, estimator: str
) -> None:
    """The other direction: a torch checkpoint (torch's generator state) continues in JAX."""
    jl, start = jax_learners[estimator]
    jl.state, key_before = start, jl.key
    tl = torch_learner.Learner(jl.config)
    tl.restore(jl.arrays(), RESUME_COUNTERS)

    def draws_for(key):
        return update_draws(jl, estimator, key, tl.estimator)

    tl.estimator.update(tl.state, draws_for(jax.random.PRNGKey(34)))
    arrays = tl.arrays()
    assert arrays["state.rng_key"].dtype == np.uint8
    try:
        note = jl.restore(arrays, RESUME_COUNTERS)
        assert note is not None and "derived" in note
        assert jl.key.dtype == jnp.uint32 and jl.key.shape == (2,)
        assert_restored(jl, arrays)
        key = jax.random.PRNGKey(35)
        draws = draws_for(key)
        jl.state, jax_metrics = jl.update(jl.state, key)
        assert_close_metrics(jax_metrics, tl.estimator.update(tl.state, draws))
        assert_close_arrays(jl.arrays(), {
            name: value for name, value in tl.arrays().items() if name != "state.rng_key"
        })
    finally:
        jl.state, jl.key = start, key_before


def test_a_checkpoint_without_a_usable_random_state_is_refused_by_jax(jax_learners) -> None:
    jl, start = jax_learners["pathwise"]
    arrays = {**jl.arrays(), "state.rng_key": np.zeros((3,), np.float32)}
    with pytest.raises(CheckpointError, match="neither a JAX key"):
        jl.restore(arrays, {"updates": 0})
    jl.state = start


def test_a_jax_run_folder_resumes_under_torch_from_the_command_line(
    jax_learners, runner, workdir, monkeypatch
) -> None:
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")
    jl, start = jax_learners["pathwise"]
    jl.state, _ = jl.update(start, jax.random.PRNGKey(41))
    counters = {"updates": 1, "skills_executed": 64, "primitive_steps": 320,
                "train_seconds": 1.0, "devices": "1 x cpu"}
    meta = {"config": jl.config.model_dump(mode="json"), "env": jl.config.env,
            "backend": "jax", "algo": "opeb", "estimator": "pathwise", "counters": counters}
    save_checkpoint(workdir / "run" / "run.ckpt", Checkpoint(meta, jl.arrays()))
    result = runner.invoke(app, ["train", "--resume", "run", "--backend", "torch",
                                 "--set", "budget.updates=3"])
    assert result.exit_code == 0, result.output
    resumed = load_checkpoint(workdir / "run")
    assert resumed.meta["backend"] == "torch"
    assert resumed.counters["updates"] == 3 and resumed.counters["skills_executed"] == 64 + 2 * 32
    assert resumed.arrays["state.policy_opt.adam.count"] == 3 * 2  # two skillset steps a round
    assert resumed.arrays["replay.size"] == 48


def test_a_jax_trained_checkpoint_is_evaluated_and_drawn_with_torch(
    jax_learners, runner, tmp_path, short_fits
) -> None:
    jl, start = jax_learners["pathwise"]
    jl.state, _ = jl.update(start, jax.random.PRNGKey(5))
    meta = {"config": jl.config.model_dump(mode="json"), "env": jl.config.env,
            "backend": "jax", "estimator": jl.config.estimator, "counters": {"updates": 1}}
    path = save_checkpoint(tmp_path / "run" / "run.ckpt", Checkpoint(meta, jl.arrays()))
    result = runner.invoke(app, ["eval", str(path), "--samples", "1000", "--json",
                                 "--backend", "torch"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["backend"], report["eval_backend"]) == ("jax", "torch")
    assert np.isfinite(report["nats"])
    out = tmp_path / "entropies.png"
    result = runner.invoke(app, ["viz", "entropies", str(path), "--backend", "torch",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000


# --- environments --------------------------------------------------------------------------


@pytest.mark.parametrize("name", environments.names())
def test_environments_give_the_same_s_n_on_numpy_jax_and_torch(name: str) -> None:
    env = environments.get_environment(name)
    rng = np.random.default_rng(7)
    low, high = env.action_low, env.action_high
    a = rng.uniform(1.2 * low, 1.2 * high, (64, env.action_dim)).astype(np.float32)
    noise = env.sample_noise(rng, 64)
    s_np, truth_np = env.execute(a, noise)
    s_jax, truth_jax = jax.jit(env.execute)(jnp.asarray(a), {k: jnp.asarray(v) for k, v in
                                                             noise.items()})
    s_torch, truth_torch = env.execute(
        torch.from_numpy(a), {k: torch.from_numpy(v) for k, v in noise.items()}
    )
    assert s_np.shape == (64, env.obs_dim)
    for s, truth in ((np.asarray(s_jax), np.asarray(truth_jax)),
                     (s_torch.numpy(), truth_torch.numpy())):
        np.testing.assert_allclose(s, s_np, atol=1e-6)
        np.testing.assert_allclose(truth, truth_np, atol=1e-6)
