"""The ``paper`` estimator on the torch backend: the JAX numbers, the right direction, resumes.

(a) From the same arrays and the same random inputs (drawn from the JAX update's key by
:func:`jax_paper_draws`, following the key schedule of ``backends/jax/paper.py``), two paper
updates give the same inner and outer actors, critics, persistent copies and their Adam states
in both backends, to float32 tolerance. (b) On a short torch run the critics' gradient in
``theta`` points along each copy's own autodiff gradient (mean cosine at least 0.3 over several
updates from one frozen state), as ``tests/test_paper_estimator.py`` checks for JAX. (c) A torch
paper run restored from its checkpoint file continues exactly, and a checkpoint moves between
the backends in both directions with the next update agreeing. (d) ``opeb train --preset
four-rooms-paper --backend torch`` runs.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

jax = pytest.importorskip("jax")
torch = pytest.importorskip("torch")

import test_parity as tp  # noqa: E402

from backends.jax import learner as jax_learner  # noqa: E402
from backends.torch import learner as torch_learner  # noqa: E402
from backends.torch.state import State  # noqa: E402
from opeb_cli.app import app  # noqa: E402
from opeb_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint  # noqa: E402
from opeb_cli.config import Config  # noqa: E402

# The inner actor takes SGD steps, as in the per-parameter parity test: Adam's first steps move a
# value by about its step size whatever its gradient, and the slope's gradient is near zero while
# l stays near its start (measured with Adam: 5 of 40 entries of lambda.slope off by up to 10%).
PAPER = Config.model_validate({
    "env": "four-rooms",
    "estimator": "paper",
    "budget": {"updates": 10},
    "interaction": {"skills_per_phase": 32, "replay_capacity": 48, "recent_fraction": 0.5},
    "policy": {"hidden": [2], "lr": 3e-3, "lr_final_fraction": 0.5, "optimizer": "sgd"},
    "skill_side": {"learn": True, "lr": 1e-2},
    "reward": {"inner_steps": 2, "batch": 16, "hidden": [16], "kl_critics": 2},
    "paper": {"inner_steps": 2, "batch": 8, "outer_steps": 2, "outer_candidates": 2,
              "copy_lr": 1e-3},
})
STATE_NAMES = ("policy.theta", "state.lambda.base", "state.kappa", "state.nu",
               "state.copies.posterior.0.weight", "state.copies.kl_critic.0.weight")
# After two updates these are far below the absolute tolerance (measured: |slope| <= 3e-6, with
# SGD on the inner actor; |log l| <= 3e-3), so they are also compared to their own size.
SMALL = ("state.lambda.slope", "skill_side.log_side")


@pytest.fixture(autouse=True)
def eager_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")


def copy_step_draws(learner, buffer: dict, key, batch: int, candidates: int) -> dict:
    """``paper.copy_step``'s draws: a reward step's and its block noise ``[candidates, 1, 2]``."""
    draws = tp.reward_step_draws(learner, buffer, key, batch, copies=1)
    draws["eps"] = jax.random.normal(jax.random.split(key, 7)[0], (candidates, 1, 2))
    return draws


@functools.cache
def jitted_copy_draws(learner):
    """:func:`copy_step_draws` for a stack of keys, jitted once per learner."""
    pc = learner.config.paper
    return jax.jit(jax.vmap(
        lambda k, b: copy_step_draws(learner, b, k, pc.batch, pc.candidates), in_axes=(0, None)
    ))


def jax_paper_draws(learner, key) -> dict:
    """``paper.make_update``'s draws from ``key``: shared steps, the copies' steps, the copies'
    reference batch, the pathwise batch, the outer critic's noise and the report batch."""
    config, buffer, pc = learner.config, learner.state["replay"], learner.config.paper
    reward_draws = tp.jitted_draws(learner, "reward", config.reward.batch)
    skill = tp.jitted_draws(learner, "skillset", config.reward.batch)
    copy_draws = jitted_copy_draws(learner)
    k_shared, k_copies, k_ref, k_path, k_outer, k_report = jax.random.split(key, 6)
    return tp.to_torch({
        "shared": tp.stacked([
            reward_draws(k, buffer) for k in jax.random.split(k_shared, config.reward.inner_steps)
        ]),
        "copies": tp.stacked([
            copy_draws(jax.random.split(step_key, learner.n_theta), buffer)
            for step_key in jax.random.split(k_copies, pc.inner_steps)
        ]),
        "reference": skill(k_ref),
        "pathwise": skill(k_path),
        "outer": jax.random.normal(k_outer, (pc.outer_steps, pc.outer_candidates)),
        "report": skill(k_report),
    })


@pytest.fixture(scope="module")
def jax_paper() -> tuple:
    """A JAX paper learner with two phases of replay (run in torch from its initial arrays)."""
    return learner_with_replay(PAPER)


def learner_with_replay(config: Config) -> tuple:
    """A JAX learner of ``config`` with two phases of replay, and that state."""
    jl = jax_learner.Learner(config)
    tl = torch_learner.Learner(config)
    tl.state = State.from_arrays(jl.arrays())
    tl.interact()
    tl.interact()
    arrays = tl.arrays()
    replay = {name: jax.numpy.asarray(arrays[f"replay.{name}"]) for name in jl.state["replay"]}
    stats = (jax.numpy.asarray(arrays["reward.obs_mean"]),
             jax.numpy.asarray(arrays["reward.obs_std"]))
    jl.state = {**jl.state, "replay": replay, "obs_stats": stats}
    return jl, jl.state


def torch_twin(jl):
    """A torch paper estimator holding the JAX learner's current arrays, state and all."""
    state = State.from_arrays(jl.arrays())
    problem = torch_learner.make_problem(jl.config, jl.env)
    estimator = torch_learner.make_estimator(problem, jl.config, state)
    estimator.load_state_arrays(state, jl.arrays())
    return state, estimator


def test_two_paper_updates_agree_with_jax(jax_paper) -> None:
    jl, start = jax_paper
    jl.state = start
    state, estimator = torch_twin(jl)
    initial = tp.full_arrays(state, estimator)
    for seed in (21, 22):
        key = jax.random.PRNGKey(seed)
        draws = jax_paper_draws(jl, key)
        jl.state, jax_metrics = jl.update(jl.state, key)
        torch_metrics = estimator.update(state, draws)
        assert set(torch_metrics) == set(jax_metrics)
        assert_close_paper_metrics(jax_metrics, torch_metrics)
    final, expected = tp.full_arrays(state, estimator), jl.arrays()
    tp.assert_close_arrays(expected, final)
    for name in SMALL:  # values far below the absolute tolerance: compared on their own scale
        scale = np.max(np.abs(expected[name]))
        assert scale > 0, name
        np.testing.assert_allclose(final[name], expected[name], rtol=0, atol=1e-3 * scale)
    for name in STATE_NAMES:  # the comparison is not of untouched arrays
        assert not np.allclose(final[name], initial[name], atol=1e-5), name
    for name in SMALL:
        assert not np.array_equal(final[name], initial[name]), name
    jl.state = start


@pytest.mark.long
def test_the_ablations_agree_with_jax_and_do_what_they_say() -> None:
    """``paper.copies: rebuilt`` and ``paper.outer_critic: false`` together (one compile), with
    ``f_lambda``'s gradient held to a norm below its own (measured: 0.055)."""
    paper = PAPER.paper.model_copy(update={"copies": "rebuilt", "outer_critic": False})
    policy = PAPER.policy.model_copy(update={"max_grad_norm": 0.03})
    jl, start = learner_with_replay(PAPER.model_copy(update={"paper": paper, "policy": policy}))
    # copies that differ from the shared networks before the update
    start = {**start, "copies": jax.tree_util.tree_map(lambda x: x + 0.5, start["copies"])}
    jl.state = start
    state, estimator = torch_twin(jl)
    key = jax.random.PRNGKey(31)
    draws = jax_paper_draws(jl, key)
    jl.state, jax_metrics = jl.update(jl.state, key)
    assert_close_paper_metrics(jax_metrics, estimator.update(state, draws))
    tp.assert_close_arrays(jl.arrays(), tp.full_arrays(state, estimator))
    # rebuilt: the copies before the update do not matter
    updated = jl.arrays()["state.copies.posterior.0.weight"]
    other = {**start, "copies": jax.tree_util.tree_map(lambda x: x - 0.5, start["copies"])}
    again, _ = jl.update(other, key)
    np.testing.assert_array_equal(np.asarray(again["copies"]["posterior"][0][0]), updated)
    # no outer critic: Q_nu is never fitted, yet l moves by the inner critics' slope
    assert not np.any(jl.arrays()["state.nu"])
    assert float(jax_metrics["grad_log_side"]) != 0.0


def assert_close_paper_metrics(jax_metrics: dict, torch_metrics: dict) -> None:
    """The metrics agree; cosines and the slopes' signal-to-noise ratio are ratios of
    differences of nearly equal numbers, compared more loosely (as in ``test_parity``). With two
    inner steps the ratio's denominator is half the difference of a copy's two slopes: measured
    1.05e-2 relative between the backends after two updates, hence 3e-2."""
    loose = {**tp.SENSITIVE, "gradient_cosine_vs_copies": 1e-2, "critic_slope_snr_median": 3e-2}
    for name, expected in jax_metrics.items():
        np.testing.assert_allclose(
            float(torch_metrics[name]), float(expected), rtol=loose.get(name, 1e-3), atol=1e-4,
            err_msg=name,
        )


# --- (b) the critics' gradient points along the copies' own autodiff gradient ------------------

COSINE_UPDATES = 30  # tests/test_paper_estimator.py trains 100 in JAX; 30 already leave the start


def frozen_update(learner, arrays: dict, seed: int) -> dict:
    """One update of a fresh torch paper estimator from ``arrays`` (its own draws, ``seed``)."""
    state = State.from_arrays(arrays)
    estimator = torch_learner.make_estimator(learner.problem, learner.config, state)
    estimator.load_state_arrays(state, arrays)
    generator = torch.Generator().manual_seed(seed)
    return estimator.update(state, estimator.draw(generator, state))


@pytest.mark.long
def test_the_torch_critics_gradient_points_along_the_autodiff_gradient() -> None:
    from test_paper_estimator import FOUR_ROOMS

    config = Config.model_validate({**FOUR_ROOMS, "budget": {"updates": COSINE_UPDATES}})
    learner = torch_learner.Learner(config)
    for _ in range(COSINE_UPDATES):
        learner.step()
    frozen = learner.arrays()
    cosines = [
        float(frozen_update(learner, frozen, 1000 + seed)["gradient_cosine_vs_copies"])
        for seed in range(8)  # several updates, each from the same frozen state
    ]
    print(f"mean cosine {np.mean(cosines):.3f} over {len(cosines)} updates")  # shown with -s
    assert np.mean(cosines) >= 0.3, cosines


# --- (c) checkpoints: within torch, and across the backends ---------------------------------


def test_a_restored_torch_paper_run_continues_exactly(tmp_path) -> None:
    config = PAPER.model_copy(update={"policy": PAPER.policy.model_copy(update={"optimizer":
                                                                                "adam"})})
    straight = torch_learner.Learner(config)
    for _ in range(3):
        straight.step()
    first = torch_learner.Learner(config)
    first.step()
    meta = {"config": config.model_dump(mode="json"), "backend": "torch", "algo": "opeb",
            "estimator": "paper", "counters": dict(first.counters)}
    path = save_checkpoint(tmp_path / "run.ckpt", Checkpoint(meta=meta, arrays=first.arrays()))
    loaded = load_checkpoint(path)
    resumed = torch_learner.Learner(config)
    assert resumed.restore(loaded.arrays, loaded.counters) is None  # torch's own generator
    for _ in range(2):
        resumed.step()
    assert resumed.counters["updates"] == 3
    expected = straight.arrays()
    assert set(resumed.arrays()) == set(expected)
    for name, value in resumed.arrays().items():
        np.testing.assert_array_equal(value, expected[name], err_msg=name)


def test_the_torch_paper_checkpoint_has_the_jax_layout(jax_paper) -> None:
    """Every array name, shape and dtype of the JAX paper learner's state, and no other."""
    jl, _ = jax_paper
    expected = jl.arrays()
    written = torch_learner.Learner(PAPER).arrays()
    assert set(written) == set(expected)
    for name, value in expected.items():
        if name != "state.rng_key":
            assert (written[name].shape, written[name].dtype) == (value.shape, value.dtype), name
    np.testing.assert_array_equal(written["policy.theta"], written["state.lambda.base"])
    assert written["state.copies_opt.networks.adam.count"].shape == (jl.n_theta,)


def test_a_jax_paper_run_resumes_under_torch_and_its_next_update_agrees(jax_paper) -> None:
    jl, start = jax_paper
    jl.state, _ = jl.update(start, jax.random.PRNGKey(31))
    arrays = jl.arrays()
    try:
        tl = torch_learner.Learner(jl.config)
        note = tl.restore(arrays, tp.RESUME_COUNTERS)
        assert note is not None and "reseeded" in note
        tp.assert_restored(tl, arrays)
        assert_next_updates_agree(jl, tl, jax.random.PRNGKey(32))
    finally:
        jl.state = start


def test_a_torch_paper_run_resumes_under_jax_and_its_next_update_agrees(jax_paper) -> None:
    jl, start = jax_paper
    key_before = jl.key
    tl = torch_learner.Learner(jl.config)
    tl.restore(jl.arrays(), tp.RESUME_COUNTERS)
    tl.estimator.update(tl.state, jax_paper_draws(jl, jax.random.PRNGKey(34)))
    arrays = tl.arrays()
    assert arrays["state.rng_key"].dtype == np.uint8
    try:
        note = jl.restore(arrays, tp.RESUME_COUNTERS)
        assert note is not None and "derived" in note
        tp.assert_restored(jl, arrays)
        assert_next_updates_agree(jl, tl, jax.random.PRNGKey(35))
    finally:
        jl.state, jl.key = start, key_before


def assert_next_updates_agree(jl, tl, key) -> None:
    """One more update on each backend from the same draws: the same metrics and arrays."""
    draws = jax_paper_draws(jl, key)
    jl.state, jax_metrics = jl.update(jl.state, key)
    assert_close_paper_metrics(jax_metrics, tl.estimator.update(tl.state, draws))
    tp.assert_close_arrays(jl.arrays(), without_key(tl.arrays()))


def without_key(arrays: dict) -> dict:
    return {name: value for name, value in arrays.items() if name != "state.rng_key"}


# --- (d) the command line ----------------------------------------------------------------------

SMALL_SETS = [
    "interaction.skills_per_phase=16", "interaction.replay_capacity=32", "policy.hidden=[2]",
    "reward.inner_steps=1", "reward.batch=8", "reward.hidden=[8]", "paper.inner_steps=1",
    "paper.batch=4", "paper.outer_steps=1", "paper.outer_candidates=1", "budget.updates=2",
    "logging.quick_eval_every=100", "logging.checkpoint_every=1",
]


def test_the_four_rooms_paper_preset_trains_with_torch(runner, workdir) -> None:
    sets = [arg for value in SMALL_SETS for arg in ("--set", value)]
    result = runner.invoke(app, ["train", "--preset", "four-rooms-paper", "--backend", "torch",
                                 "--out", "run", *sets])
    assert result.exit_code == 0, result.output
    written = load_checkpoint(workdir / "run")
    assert (written.meta["backend"], written.meta["estimator"]) == ("torch", "paper")
    assert written.counters["updates"] == 2
    assert written.arrays["state.copies_opt.networks.adam.count"].tolist() == [2] * 40
