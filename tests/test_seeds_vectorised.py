"""``opeb train --seeds LIST --vectorise``: the seeds in one process, on one seed axis.

A vectorised seed starts from exactly its single run's state and follows its trajectory up to
float rounding; its folder is a normal run folder that resumes (as a folder of seeds, and alone);
Ctrl-C stops every seed with its checkpoint; what cannot be stacked is refused before anything is
written. The loop's bookkeeping (records, checkpoints, a failing seed) is tested on a fake stack.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import TINY_RUN
from test_cli import assert_one_line_error

from backends.loop import run_loop
from backends.seed_loop import run_seed_loop
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config

REPO = Path(__file__).resolve().parents[1]
VECTORISED = [*TINY_RUN, "--vectorise"]


def rows(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (folder / "metrics.jsonl").open()]


def assert_same_trajectory(ours: list[dict], theirs: list[dict]) -> None:
    """The same records, their numbers equal up to float rounding (times aside)."""
    assert [row["updates"] for row in ours] == [row["updates"] for row in theirs]
    for mine, single in zip(ours, theirs):
        for key in ("reward", "log_q", "kl_replay", "skill_side", "skills_executed"):
            assert mine[key] == pytest.approx(single[key], rel=1e-3, abs=1e-4), key


def tiny_config(seed: int) -> Config:
    from opeb_cli.resolve import resolve_config

    sets = ["budget.updates=24", "logging.log_every=2", "logging.checkpoint_every=8"]
    return resolve_config(None, "smoke", None, sets, seed, "jax", None)


@pytest.mark.slow
def test_a_stacked_seed_starts_as_its_single_run_and_its_first_update_matches() -> None:
    pytest.importorskip("jax")
    from backends.jax.learner import Learner
    from backends.jax.seed_stack import SeedStack

    stack = SeedStack([Learner(tiny_config(seed)) for seed in (0, 3)])
    single = Learner(tiny_config(3))
    before = single.arrays()
    assert set(stack.arrays(1)) == set(before)
    for name, value in before.items():  # the initial state, key included: exactly
        np.testing.assert_array_equal(stack.arrays(1)[name], value, err_msg=name)
    assert not np.array_equal(stack.arrays(0)["policy.theta"], before["policy.theta"])
    ours, theirs = stack.step()[1], single.step()
    after = single.arrays()
    np.testing.assert_array_equal(stack.arrays(1)["state.rng_key"], after["state.rng_key"])
    for name, value in after.items():  # after an update: up to float rounding
        np.testing.assert_allclose(stack.arrays(1)[name], value, rtol=1e-4, atol=1e-5)
    for name, value in theirs.items():
        if name != "updates_per_second":
            assert ours[name] == pytest.approx(value, rel=1e-4, abs=1e-5), name
    assert stack.counters[1] == {**single.counters}


@pytest.mark.slow
def test_vectorised_seeds_write_normal_run_folders_that_resume(runner, workdir, tiny_run) -> None:
    # 16 of the tiny run's 24 updates on a seed axis, then the rest as a folder of seeds.
    result = runner.invoke(app, [*VECTORISED, "--seeds", "0-1", "--set", "budget.updates=16",
                                 "--out", "run"])  # fmt: skip
    assert result.exit_code == 0, result.output
    run = workdir / "run"
    assert json.loads((run / "seeds.json").read_text())["vectorise"] is True
    for seed in (0, 1):
        folder = run / f"seed-{seed}"
        names = {path.name for path in folder.iterdir()}
        assert {"config.yaml", "metrics.jsonl", "run.json", "run.ckpt", "checkpoints"} <= names
        assert [path.name for path in (folder / "checkpoints").iterdir()] == ["update-000008.ckpt"]
        checkpoint = load_checkpoint(folder)
        assert checkpoint.config["seed"] == seed and checkpoint.counters["updates"] == 16
        assert (run / "logs" / f"seed-{seed}.log").read_text().startswith("training four-rooms")
    assert [row["reward"] for row in rows(run / "seed-0")] != [
        row["reward"] for row in rows(run / "seed-1")
    ]
    resumed = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=24"])
    assert resumed.exit_code == 0, resumed.output
    assert "on one seed axis" in resumed.output
    assert [load_checkpoint(run / f"seed-{s}").counters["updates"] for s in (0, 1)] == [24, 24]
    # seed 0, trained vectorised and resumed, follows the uninterrupted single run of seed 0
    assert_same_trajectory(rows(run / "seed-0"), rows(tiny_run))
    alone = runner.invoke(app, ["train", "--resume", "run/seed-1", "--set", "budget.updates=26"])
    assert alone.exit_code == 0, alone.output
    assert load_checkpoint(run / "seed-1").counters["updates"] == 26


@pytest.mark.slow
@pytest.mark.long
def test_ctrl_c_stops_every_vectorised_seed_with_its_checkpoint(tmp_path) -> None:
    pytest.importorskip("jax")
    # The tiny run's own config (its vmapped step is then in the session's compilation cache),
    # signalled at its first record (update 2 of 24).
    args = [*VECTORISED, "--seeds", "0-1", "--out", "run"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen(
        [sys.executable, "-m", "opeb_cli", *args], cwd=tmp_path, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    run = tmp_path / "run"
    deadline = time.monotonic() + 240
    while not all((run / f"seed-{s}" / "metrics.jsonl").stat().st_size > 0
                  if (run / f"seed-{s}" / "metrics.jsonl").exists() else False
                  for s in (0, 1)):  # fmt: skip
        assert process.poll() is None and time.monotonic() < deadline, process.stdout.read()
        time.sleep(0.02)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=240)
    assert process.returncode == 130, output
    assert "continue with: opeb train --resume run" in output
    done = [load_checkpoint(run / f"seed-{s}").counters["updates"] for s in (0, 1)]
    assert done[0] == done[1] and 0 < done[0] < 24, output
    assert "Ctrl-C" in (run / "logs" / "seed-0.log").read_text()
    resumed = subprocess.run(
        [sys.executable, "-m", "opeb_cli", "train", "--resume", "run"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert [load_checkpoint(run / f"seed-{s}").counters["updates"] for s in (0, 1)] == [24, 24]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--backend", "torch"], "the torch backend trains one seed per process"),
        (["--set", "estimator=per-parameter"], "the per-parameter estimator"),
        (["--algo", "eb"], "the eb baseline"),
    ],
)
def test_what_cannot_be_stacked_is_refused_before_anything_is_written(
    runner, workdir, args: list[str], expected: str
) -> None:
    pytest.importorskip("jax")
    result = runner.invoke(app, [*VECTORISED, "--seeds", "0-1", *args, "--out", "run"])
    assert_one_line_error(result, expected)
    assert "drop --vectorise" in result.stderr
    assert not (workdir / "run").exists()


def test_vectorise_without_seeds_is_refused(runner, workdir) -> None:
    result = runner.invoke(app, [*VECTORISED, "--out", "run"])
    assert_one_line_error(result, "give --seeds")
    assert not (workdir / "run").exists()


class FakeLearner:
    """One seed that counts its updates; step ``fail_at`` fails."""

    def __init__(self, seed: int, fail_at: int | None = None) -> None:
        self.seed, self.fail_at = seed, fail_at
        self.n_theta = 5
        self.counters = {"updates": 0, "skills_executed": 0, "primitive_steps": 0,
                         "train_seconds": 0.0}  # fmt: skip

    def step(self) -> dict[str, float]:
        self.counters["updates"] += 1
        return {"reward": float(self.seed * 100 + self.counters["updates"])}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"policy.theta": np.full(2, self.seed * 100.0 + self.counters["updates"])}


class FakeStack:
    def __init__(self, learners: list[FakeLearner]) -> None:
        self.learners = learners
        self.n_theta = 5

    @property
    def counters(self) -> list[dict[str, Any]]:
        return [learner.counters for learner in self.learners]

    def __len__(self) -> int:
        return len(self.learners)

    def step(self) -> list[Any]:
        out = []
        for learner in self.learners:
            if learner.counters["updates"] + 1 == learner.fail_at:
                out.append(FloatingPointError(f"seed {learner.seed} became NaN"))
            else:
                out.append(learner.step())
        return out

    def keep(self, indices: list[int]) -> None:
        self.learners = [self.learners[index] for index in indices]

    def arrays(self, index: int) -> dict[str, np.ndarray]:
        return self.learners[index].arrays()


class Calls:
    """Hooks that write down what they were asked, and stop at ``stop_at``."""

    def __init__(self, stop_at: int | None = None) -> None:
        self.calls: list[tuple] = []
        self.stop_at = stop_at
        self.seen = 0

    def record(self, metrics: dict[str, Any]) -> None:
        self.calls.append(("record", metrics["updates"], metrics["reward"]))

    def checkpoint(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        self.calls.append(("checkpoint", counters["updates"], float(arrays["policy.theta"][0])))

    def quick_eval(self, arrays: dict[str, np.ndarray]) -> dict[str, float]:
        self.calls.append(("quick_eval", float(arrays["policy.theta"][0])))
        return {"quick_nats": 1.0}

    def should_stop(self) -> bool:
        self.seen += 1
        return self.stop_at is not None and self.seen >= self.stop_at


def test_the_seed_loop_records_and_checkpoints_each_seed_as_its_single_loop_would() -> None:
    config = Config.model_validate(
        {"budget": {"updates": 10},
         "logging": {"log_every": 3, "quick_eval_every": 4, "checkpoint_every": 5}}
    )  # fmt: skip
    singles = []
    for seed, stop_at in ((0, None), (1, 7)):
        hooks = Calls(stop_at)
        run_loop(FakeLearner(seed), config, hooks, resumed=False)
        singles.append(hooks.calls)
    # seed 2 fails at its 6th update: it leaves with its update-5 checkpoint, the others go on
    hooks = [Calls(), Calls(7), Calls()]
    stack = FakeStack([FakeLearner(0), FakeLearner(1), FakeLearner(2, fail_at=6)])
    outcomes = run_seed_loop(stack, config, hooks, resumed=False)
    assert hooks[0].calls == singles[0] and hooks[1].calls == singles[1]
    assert [outcome.counters["updates"] for outcome in outcomes] == [10, 7, 5]
    assert [outcome.error is None for outcome in outcomes] == [True, True, False]
    assert hooks[2].calls[-1] == ("checkpoint", 5, 205.0)
    assert all(call[1] <= 5 for call in hooks[2].calls if call[0] != "quick_eval")


class Interruptible(Calls):
    """A seed's hooks that a Ctrl-C stops, as ``RunHooks`` are; ``press`` is (the stacked
    trainer's signal handler, the update whose record presses Ctrl-C)."""

    def __init__(self, press: tuple[Any, int] | None = None) -> None:
        super().__init__()
        self.stop_reason: str | None = None
        self.press = press

    def record(self, metrics: dict[str, Any]) -> None:
        super().record(metrics)
        if self.press is not None and metrics["updates"] == self.press[1]:
            self.press[0].handle(signal.SIGINT, None)

    def interrupt(self, signum: int, frame: Any) -> None:
        self.stop_reason = "Ctrl-C (SIGINT)"

    def should_stop(self) -> bool:
        return self.stop_reason is not None


def test_a_ctrl_c_between_two_seeds_checks_stops_every_seed_at_the_same_update() -> None:
    from io import StringIO

    from rich.console import Console

    from opeb_cli.stacked_seeds import _Stop

    config = Config.model_validate(
        {"budget": {"updates": 10},
         "logging": {"log_every": 1, "quick_eval_every": 100, "checkpoint_every": 100}}
    )  # fmt: skip
    stop = _Stop(Console(file=StringIO()))
    # Ctrl-C while seed 1 records update 4, after seed 0 was asked whether to stop at update 4:
    # handled at once, it stopped seed 1 at update 4 and seed 0 at update 5.
    hooks = [Interruptible(), Interruptible((stop, 4))]
    stop.hooks = hooks
    stack = FakeStack([FakeLearner(0), FakeLearner(1)])
    outcomes = run_seed_loop(stack, config, hooks, resumed=False, before_checks=stop.deliver)
    assert [outcome.counters["updates"] for outcome in outcomes] == [5, 5]
    assert [seed_hooks.calls[-1][:2] for seed_hooks in hooks] == [("checkpoint", 5)] * 2
