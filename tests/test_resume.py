"""``opeb train --resume``: which options it takes, what it does to the run folder, and exactness.

The rules and the folder handling run on the fake backend (milliseconds). The real JAX learner
shows that a run stopped at any update and resumed gives the metrics and the final state of the
uninterrupted run, bit for bit, and that two runs with one seed are identical, eval nats included.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import TINY_RUN

from opeb_cli import evaluation, history
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config
from opeb_cli.resume import changed_keys, truncate_metrics
from opeb_cli.training import RunHooks

FAKE = ["train", "--preset", "smoke", "--backend", "jax"]
FAKE_BUDGET = ["--set", "budget.updates=30", "--set", "logging.log_every=5"]
TIME_FIELDS = {"train_seconds", "updates_per_second"}


def rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def updates_of(run: Path) -> list[int]:
    return [row["updates"] for row in rows(run)]


def untimed(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIME_FIELDS} for row in records]


def assert_one_line_error(result, expected: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert "Traceback" not in result.output


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# --- the rules, on the fake backend --------------------------------------------------------


@pytest.fixture
def fake_run(runner, workdir, fake_backend) -> Path:
    """A finished fake run of 30 updates, checkpointed every 10, in ``run``."""
    args = [*FAKE, *FAKE_BUDGET, "--set", "logging.checkpoint_every=10", "--out", "run"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return workdir / "run"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--set", "reward.lr=0.5"], "--resume cannot change 'reward.lr' (0.001 -> 0.5)"),
        (["--set", "estimator=per-parameter"], "cannot change 'estimator'"),
        (["--seed", "5"], "cannot change 'seed' (0 -> 5)"),
        (["--set", "policy.hidden=[8]"], "cannot change 'policy.hidden'"),
        (["--env", "elsewhere"], "is a checkpoint of environment 'four-rooms', not 'elsewhere'"),
        (["--preset", "smoke"], "drop --preset"),
        (["--config", "run/config.yaml"], "drop --config"),
        (["--out", "other"], "drop --out"),
        (["--set", "budget.updates=30"], "the run already has 30 updates"),
        (["--set", "budget.updates=0"], "'budget.updates'"),
        (["--set", "logging.nope=1"], "unknown config key 'logging.nope'"),
    ],
)
def test_resume_refuses_what_would_change_the_run_and_touches_nothing(
    runner, fake_run: Path, fake_backend, args: list[str], expected: str
) -> None:
    before = snapshot(fake_run)
    result = runner.invoke(app, ["train", "--resume", "run", *args])
    assert_one_line_error(result, expected)
    assert snapshot(fake_run) == before
    assert len(fake_backend.seen) == 1


def test_resume_extends_the_budget_and_continues_the_counters(
    runner, fake_run: Path, fake_backend
) -> None:
    result = runner.invoke(
        app,
        ["train", "--resume", "run", "--seed", "0", "--env", "four-rooms", "--backend", "jax"]
        + ["--set", "budget.updates=50", "--set", "logging.log_every=10", "--set", "seed=0"],
    )
    assert result.exit_code == 0, result.output
    assert f"resuming {Path('run')} at update 30" in result.stdout
    assert updates_of(fake_run) == [5, 10, 15, 20, 25, 30, 40, 50]
    assert load_checkpoint(fake_run).counters["updates"] == 50
    config = Config.model_validate(yaml.safe_load((fake_run / "config.yaml").read_text()))
    assert (config.budget.updates, config.logging.log_every) == (50, 10)
    assert fake_backend.seen[1] == config


def test_resume_drops_records_after_the_checkpoint_and_a_cut_line(
    runner, workdir, fake_backend
) -> None:
    def crash_at_27(hooks, update: int) -> None:
        if update == 27:
            raise RuntimeError("simulated crash")

    fake_backend.step = crash_at_27
    args = [*FAKE, *FAKE_BUDGET, "--set", "logging.checkpoint_every=10", "--out", "run"]
    crashed = runner.invoke(app, args)
    assert isinstance(crashed.exception, RuntimeError)
    run = workdir / "run"
    with (run / "metrics.jsonl").open("a") as metrics:
        metrics.write('{"updates": 27, "rew')  # the writer was killed mid-line
    (run / ".tmp-abc.ckpt").write_bytes(b"half a checkpoint")
    assert load_checkpoint(run).counters["updates"] == 20
    fake_backend.step = lambda hooks, update: None
    result = runner.invoke(app, ["train", "--resume", str(run / "run.ckpt")])
    assert result.exit_code == 0, result.output
    assert "dropped 2 metrics record(s) after update 20" in result.stdout
    assert updates_of(run) == [5, 10, 15, 20, 25, 30]
    assert not (run / ".tmp-abc.ckpt").exists()


def test_resume_from_an_older_kept_checkpoint(runner, workdir, fake_backend) -> None:
    args = [*FAKE, "--set", "budget.updates=50", "--set", "logging.log_every=10", "--out", "run"]
    result = runner.invoke(app, [*args, "--set", "logging.checkpoint_every=10"])
    assert result.exit_code == 0, result.output
    run = workdir / "run"
    assert [count for count, _ in history.kept(run)] == [30, 40]
    older = history.history_path(run, 30)
    result = runner.invoke(app, ["train", "--resume", str(older), "--set", "budget.updates=60"])
    assert result.exit_code == 0, result.output
    assert "deleted 1 kept checkpoint(s) after update 30" in result.stdout
    assert updates_of(run) == [10, 20, 30, 40, 50, 60]
    assert load_checkpoint(run).counters["updates"] == 60
    assert [count for count, _ in history.kept(run)] == [40, 50]


def test_resume_time_budget_counts_the_time_already_trained(
    runner, make_checkpoint, fake_backend
) -> None:
    path = make_checkpoint(train_seconds=100.0)
    spent = runner.invoke(app, ["train", "--resume", str(path), "--set", "budget.seconds=100"])
    assert_one_line_error(spent, "time budget of 100 s is spent (100 s trained)")
    fake_backend.step = lambda hooks, update: time.sleep(0.01)
    result = runner.invoke(app, ["train", "--resume", str(path), "--set", "budget.seconds=100.05"])
    assert result.exit_code == 0, result.output
    assert "stopped early: the time budget of 100.05 s ran out" in result.stdout
    assert 3 < load_checkpoint(path).counters["updates"] < 300


def test_resume_with_a_backend_that_cannot_resume(runner, fake_run, fake_backend) -> None:
    fake_backend.train = lambda config, hooks: {}
    before = snapshot(fake_run)
    result = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=40"])
    assert_one_line_error(result, "the jax backend cannot resume a run yet")
    assert snapshot(fake_run) == before


def test_truncate_metrics_keeps_records_up_to_the_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"updates": 10}\n{"updates": 20}\n[1]\n{"updates": 30}\n{"upd')
    assert truncate_metrics(path, 20) == 3
    assert path.read_text() == '{"updates": 10}\n{"updates": 20}\n'
    assert truncate_metrics(path, 20) == 0
    assert truncate_metrics(tmp_path / "missing.jsonl", 5) == 0


def test_changed_keys_names_every_difference() -> None:
    old = {"a": 1, "b": {"c": [1], "d": 2}}
    new = {"a": 1, "b": {"c": [2], "d": 2, "e": 3}}
    assert changed_keys(old, new) == [("b.c", [1], [2]), ("b.e", None, 3)]


# --- the real JAX learner ------------------------------------------------------------------


def all_arrays(run: Path) -> dict[str, np.ndarray]:
    return load_checkpoint(run / "run.ckpt").arrays


@pytest.mark.slow
def test_a_resumed_run_gives_the_metrics_and_state_of_an_uninterrupted_one(
    runner, tmp_path, monkeypatch, tiny_run: Path
) -> None:
    record = RunHooks.record

    def ctrl_c_at_update_10(hooks, metrics) -> None:
        record(hooks, metrics)
        if metrics["updates"] == 10:
            os.kill(os.getpid(), signal.SIGINT)  # lands during the record: stops after update 10

    monkeypatch.setattr(RunHooks, "record", ctrl_c_at_update_10)
    run = tmp_path / "run"
    stopped = runner.invoke(app, [*TINY_RUN, "--out", str(run)])
    assert stopped.exit_code == 130, stopped.output
    at_stop = load_checkpoint(run).counters
    assert at_stop["updates"] == 10
    monkeypatch.setattr(RunHooks, "record", record)
    resumed = runner.invoke(app, ["train", "--resume", str(run)])
    assert resumed.exit_code == 0, resumed.output
    assert untimed(rows(run)) == untimed(rows(tiny_run))
    expected, got = all_arrays(tiny_run), all_arrays(run)
    assert sorted(got) == sorted(expected)
    for name, value in expected.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    later = [row["train_seconds"] for row in rows(run) if row["updates"] > 10]
    assert min(later) > at_stop["train_seconds"]  # the clock goes on from the checkpoint's


@pytest.mark.slow
def test_same_seed_gives_identical_metrics_and_eval_nats(
    runner, tmp_path, monkeypatch, tiny_run: Path
) -> None:
    again = tmp_path / "again"
    result = runner.invoke(app, [*TINY_RUN, "--out", str(again)])
    assert result.exit_code == 0, result.output
    assert untimed(rows(again)) == untimed(rows(tiny_run))
    for name, value in all_arrays(tiny_run).items():
        np.testing.assert_array_equal(all_arrays(again)[name], value, err_msg=name)
    # The protocol in full, with the posterior fit cut to 400 steps to keep the test short.
    monkeypatch.setattr(
        evaluation, "score_samples", functools.partial(evaluation.score_samples, steps=400)
    )
    nats = []
    for run in (tiny_run, again):
        evaluated = runner.invoke(app, ["eval", str(run), "--samples", "300", "--json"])
        assert evaluated.exit_code == 0, evaluated.output
        nats.append(json.loads(evaluated.stdout)["nats"])
    assert np.isfinite(nats[0]) and nats[0] == nats[1]
