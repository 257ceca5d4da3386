"""Restarting a stalled learner (``restart.*``, :mod:`backends.restart`).

The decision and the arrays it swaps are checked directly; a forced restart is checked through
the real loop on both backends, through resume and through the JAX seed stack; and the remedy
itself on a stalled four-rooms state (``tests/fixtures/four-rooms-stalled.npz``: torch seed 3's
initial state trained 250 updates under JAX with the preset, restarts off; ``log q`` 1.09; made
by the script in ``docs/algorithm.md``, "A folded skill map"): without a restart it stays
stalled, with one it learns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backends import restart
from backends.loop import restore_counters, run_loop
from opeb_cli.checkpoint import RNG_KEY, CheckpointError
from opeb_cli.config import Config
from opeb_cli.resolve import resolve_config

FIXTURE = Path(__file__).parent / "fixtures" / "four-rooms-stalled.npz"
TINY = [
    "interaction.skills_per_phase=64",
    "reward.inner_steps=2",
    "logging.log_every=1",
    "logging.quick_eval_every=100000",
    "logging.checkpoint_every=100000",
]


class Hooks:
    """Records every metrics row and the last checkpoint."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.saved: tuple[dict, dict] | None = None

    def record(self, metrics: dict) -> None:
        self.rows.append(metrics)

    def checkpoint(self, arrays: dict, counters: dict) -> None:
        self.saved = (dict(arrays), dict(counters))

    def quick_eval(self, arrays: dict, fit: str | None = None) -> dict:
        return {}

    def should_stop(self) -> bool:
        return False


def _config(backend: str, *sets: str, seed: int = 0):
    return resolve_config(None, "four-rooms", None, [*TINY, *sets], seed, backend)


def _learner(config):
    if config.backend == "jax":
        from backends.jax.learner import Learner

        return Learner(config)
    from backends.torch.learner import Learner

    return Learner(config, device="cpu")


def test_the_decision_reads_log_q_at_the_check_only():
    config = _config("jax", "restart.below=2.5", "restart.after=250", "restart.max=2")
    low, high = {"log_q": 1.1}, {"log_q": 3.4}
    assert restart.restart_reason(config, {"updates": 250}, low) is not None
    assert restart.restart_reason(config, {"updates": 250}, high) is None
    assert restart.restart_reason(config, {"updates": 249}, low) is None
    assert restart.restart_reason(config, {"updates": 251}, low) is None
    after_one = {"updates": 500, "restarts": 1, "restarted_at": 250}
    assert "restart 2 of at most 2" in restart.restart_reason(config, after_one, low)
    spent = {"updates": 750, "restarts": 2, "restarted_at": 500}
    assert restart.restart_reason(config, spent, low) is None
    off = _config("jax", "restart.below=null")
    assert restart.restart_reason(off, {"updates": 250}, low) is None


def test_the_decision_can_read_the_quick_evaluation():
    sets = ("restart.metric=quick_nats", "restart.below=4.7", "restart.after=250")
    config = _config("jax", "logging.quick_eval_every=250", *sets)
    assert "quick nats 4.08" in restart.restart_reason(
        config, {"updates": 250}, {"log_q": 6.0, "quick_nats": 4.08}
    )
    assert restart.restart_reason(config, {"updates": 250}, {"quick_nats": 5.2}) is None
    assert restart.restart_reason(config, {"updates": 250}, {"log_q": 1.0}) is None
    with pytest.raises(ValueError, match="must be a multiple of it"):
        _config("jax", "logging.quick_eval_every=100", *sets)


def test_a_check_by_another_fit_reads_its_own_evaluation_only():
    sets = ("restart.metric=quick_nats", "restart.below=4.8", "restart.after=300")
    # the check's fit is not the quick checks': no multiple of quick_eval_every needed
    config = _config("jax", "logging.quick_eval_every=100000", "restart.fit=short", *sets)
    assert restart.own_evaluation_fit(config, {"updates": 300}) == "short"
    assert restart.own_evaluation_fit(config, {"updates": 299}) is None
    spent = {"updates": 900, "restarts": 2, "restarted_at": 600}
    assert restart.own_evaluation_fit(config, spent) is None
    # quick_nats (the default fit) high, the short fit's own evaluation low: restart
    metrics = {"quick_nats": 6.0, restart.OWN_EVALUATION: 4.1}
    reason = restart.restart_reason(config, {"updates": 300}, metrics)
    assert reason is not None and reason.startswith("quick nats (short fit) 4.10 < ")
    assert restart.restart_reason(config, {"updates": 300}, {"quick_nats": 4.1}) is None
    same = _config("jax", "logging.quick_eval_every=300", "restart.fit=default", *sets)
    assert restart.own_evaluation_fit(same, {"updates": 300}) is None
    assert restart.restart_reason(same, {"updates": 300}, {"quick_nats": 4.1}) is not None


def test_the_loop_makes_the_checks_own_evaluation_by_its_fit():
    pytest.importorskip("jax")
    sets = ("restart.metric=quick_nats", "restart.below=4.8", "restart.after=2")
    config = _config(
        "jax", "budget.updates=3", "logging.quick_eval_every=1", "restart.fit=short", *sets
    )

    class ByFit(Hooks):
        def __init__(self) -> None:
            super().__init__()
            self.fits: list[str | None] = []

        def quick_eval(self, arrays: dict, fit: str | None = None) -> dict:
            self.fits.append(fit)
            return {"quick_nats": 4.0 if fit == "short" else 7.0, "quick_stderr": 0.01}

    hooks = ByFit()
    counters = run_loop(_learner(config), config, hooks, resumed=False)
    assert hooks.fits == [None, None, "short", None]  # updates 1, 2 (and its check), 3
    assert counters["restarts"] == 1 and counters["restarted_at"] == 2
    checked = hooks.rows[1]
    assert checked["quick_nats"] == 7.0 and checked[restart.OWN_EVALUATION] == 4.0
    assert "quick nats (short fit) 4.00" in checked["restart"]


def test_the_four_rooms_pick_place_preset_checks_by_the_short_fit_and_logs_the_default():
    config = resolve_config("four-rooms-pick-place", None, None, [], 0, "jax")
    assert (config.restart.fit, config.logging.quick_eval_fit) == ("short", "default")


def test_the_decision_can_read_the_skill_side():
    sets = ("restart.metric=skill_side", "restart.below=1.0", "restart.after=250")
    config = _config("jax", *sets)
    shrunk = {"log_q": 6.0, "quick_nats": 6.0, "skill_side": 0.86}
    reason = restart.restart_reason(config, {"updates": 250}, shrunk)
    assert reason is not None and reason.startswith("skill side 0.86 < restart.below 1 at")
    assert restart.restart_reason(config, {"updates": 250}, {"skill_side": 1.10}) is None
    assert restart.restart_reason(config, {"updates": 250}, {"log_q": 0.5}) is None


def test_a_restart_keeps_the_replay_statistics_and_random_state_only():
    current = {
        "policy.theta": np.ones(3),
        "reward.posterior.0.weight": np.ones(2),
        "reward.obs_mean": np.ones(2),
        "replay.a": np.ones(4),
        "state.policy_opt.adam.mu": np.ones(3),
        RNG_KEY: np.ones(2),
    }
    fresh = {name: np.zeros_like(value) for name, value in current.items()}
    merged = restart.restarted_arrays(current, fresh)
    kept = {name for name, value in merged.items() if value.any()}
    assert kept == {"reward.obs_mean", "replay.a", RNG_KEY}
    emptied = restart.restarted_arrays(current, fresh, keep_replay=False)
    assert {name for name, value in emptied.items() if value.any()} == {"reward.obs_mean", RNG_KEY}
    with pytest.raises(ValueError, match="another layout"):
        restart.restarted_arrays(current, {**fresh, "extra": np.zeros(1)})


def test_restart_seeds_differ_by_seed_and_by_restart():
    seeds = {restart.restart_seed(seed, k) for seed in range(20) for k in (1, 2, 3)}
    assert len(seeds) == 60 and all(0 <= s < 2**32 for s in seeds)


def test_baselines_never_restart():
    config = Config(algo="vic", restart={"below": 2.0, "after": 250})
    assert restart.restart_reason(config, {"updates": 250}, {"log_q": -1.0}) is None


@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_a_forced_restart_draws_a_fresh_skillset_and_keeps_what_was_measured(backend):
    pytest.importorskip(backend)
    config = _config(backend, "budget.updates=3", "restart.below=100", "restart.after=3")
    learner = _learner(config)
    hooks = Hooks()
    counters = run_loop(learner, config, hooks, resumed=False)
    assert counters["restarts"] == 1 and counters["restarted_at"] == 3
    assert "restart 1 of at most 2" in hooks.rows[-1]["restart"]
    arrays, saved = hooks.saved
    assert saved["restarts"] == 1 and saved["skills_executed"] == 3 * 64
    fresh = learner.fresh_arrays(restart.restart_seed(config.seed, 1))
    np.testing.assert_array_equal(arrays["policy.theta"], fresh["policy.theta"])
    np.testing.assert_array_equal(
        arrays["reward.posterior.0.weight"], fresh["reward.posterior.0.weight"]
    )
    assert not np.array_equal(arrays["replay.a"], fresh["replay.a"])  # three phases kept
    assert int(arrays["replay.size"]) == 3 * 64


@pytest.mark.long
def test_a_resumed_run_restarts_where_an_uninterrupted_one_does():
    pytest.importorskip("jax")
    config = _config("jax", "budget.updates=5", "restart.below=100", "restart.after=2")
    whole = Hooks()
    counters = run_loop(_learner(config), config, whole, resumed=False)
    assert (counters["restarts"], counters["restarted_at"]) == (2, 4)

    class StopAtThree(Hooks):
        def should_stop(self) -> bool:
            return len(self.rows) >= 3

    learner, first = _learner(config), StopAtThree()
    run_loop(learner, config, first, resumed=False)
    arrays, saved = first.saved
    assert (saved["updates"], saved["restarts"], saved["restarted_at"]) == (3, 1, 2)
    learner.restore(arrays, saved)
    second = Hooks()
    counters = run_loop(learner, config, second, resumed=True)
    assert (counters["restarts"], counters["restarted_at"]) == (2, 4)
    np.testing.assert_allclose(
        second.saved[0]["policy.theta"], whole.saved[0]["policy.theta"], rtol=1e-5, atol=1e-6
    )


def test_restart_counters_in_a_checkpoint_are_checked():
    counters = {"updates": 0, "skills_executed": 0, "primitive_steps": 0, "train_seconds": 0.0}
    saved = {**counters, "updates": 9, "restarts": 1, "restarted_at": 4}
    restore_counters(counters, saved)
    assert (counters["restarts"], counters["restarted_at"]) == (1, 4)
    with pytest.raises(CheckpointError, match="restarts"):
        restore_counters(counters, {**saved, "restarts": -1})


@pytest.mark.long
def test_the_seed_stack_restarts_each_seed_from_its_own_restart_seed():
    pytest.importorskip("jax")
    from backends.jax.learner import Learner
    from backends.jax.seed_stack import SeedStack
    from backends.seed_loop import run_seed_loop

    config = _config("jax", "budget.updates=3", "restart.below=100", "restart.after=3")
    configs = [config.model_copy(update={"seed": seed}) for seed in (0, 1)]
    stacked = [Hooks(), Hooks()]
    stack = SeedStack([Learner(c) for c in configs])
    outcomes = run_seed_loop(stack, configs[0], stacked, resumed=False, seeds=[0, 1])
    assert [o.counters["restarts"] for o in outcomes] == [1, 1]
    for seed, hooks in zip((0, 1), stacked):  # every seed has left the stack: built afresh
        arrays = hooks.saved[0]
        fresh = Learner(configs[seed]).fresh_arrays(restart.restart_seed(seed, 1))
        np.testing.assert_array_equal(arrays["policy.theta"], fresh["policy.theta"])
        assert int(arrays["replay.size"]) == 3 * 64
    assert not np.array_equal(stacked[0].saved[0]["replay.a"], stacked[1].saved[0]["replay.a"])


@pytest.mark.slow
@pytest.mark.parametrize("below", [pytest.param(None, marks=pytest.mark.long), 2.5])
def test_a_stalled_four_rooms_run_learns_only_when_restarted(below):
    pytest.importorskip("jax")
    from backends.jax.learner import Learner

    sets = [
        f"restart.below={'null' if below is None else below}",
        "restart.after=251",  # the first update after the fixture's 250
        # 150 updates after the fixture's 250: on the machine of this change (an AMD EPYC,
        # float32 rounding of its own) the restarted run read log q 2.32 after 100 of them and
        # 3.53 after 150, the stalled one 1.10 (350 updates sufficed on the earlier machine)
        "budget.updates=400",
        "logging.log_every=1",
        "logging.quick_eval_every=100000",
        "logging.checkpoint_every=100000",
    ]
    config = resolve_config(None, "four-rooms", None, sets, 3, "jax")
    learner = Learner(config)
    with np.load(FIXTURE, allow_pickle=False) as stored:
        arrays = {name: stored[name] for name in stored.files}
    counters = {"updates": 250, "skills_executed": 64000, "primitive_steps": 320000}
    learner.restore(arrays, {**counters, "train_seconds": 0.0})
    hooks = Hooks()
    run_loop(learner, config, hooks, resumed=True)
    late = float(np.mean([row["log_q"] for row in hooks.rows[-10:]]))
    if below is None:
        assert "restarts" not in learner.counters
        assert late < 2.0, f"the stalled fixture learned by itself (log q {late:.2f})"
    else:
        assert learner.counters["restarts"] == 1
        assert late > 2.5, f"restarted, the stalled run still reads log q {late:.2f}"
