"""The ``opeb`` commands end to end through Typer: outputs, files written, and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import TINY_RUN

import opeb_cli
import presets
from opeb_cli import evaluation
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config

REPO = Path(__file__).resolve().parents[1]
SMOKE = ["train", "--preset", "smoke", "--backend", "jax"]
SMOKE_CONFIG = Config.model_validate(presets.load("smoke"))
SMOKE_UPDATES = SMOKE_CONFIG.budget.updates
SMOKE_LOG_EVERY = SMOKE_CONFIG.logging.log_every


def assert_one_line_error(result, *expected: str) -> None:
    """Exit code 2, one ``error:`` line on stderr naming the problem, no traceback."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in expected:
        assert text in lines[0]
    assert "Traceback" not in result.output


def random_bytes(path: Path) -> Path:
    path.write_bytes(np.random.default_rng(0).bytes(256))
    return path


def fake_result(samples: int = 100) -> evaluation.EvalResult:
    return evaluation.EvalResult(
        nats=2.5, stderr=0.1, exp_nats=float(np.exp(2.5)), h_z=0.0, h_z_given_sn=-2.5,
        samples=samples, seed=0, fit_steps=10, best_step=10,
    )


def fake_score(z: np.ndarray, *args, **kwargs) -> evaluation.EvalResult:
    """``evaluation.score_samples`` without a fit: the real rollouts, a made-up result."""
    return fake_result(len(z))


def run_without_jax_or_torch(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``opeb ARGS`` in a fresh interpreter where importing jax or torch fails."""
    script = (
        "import sys\n"
        "sys.modules['jax'] = None\n"
        "sys.modules['torch'] = None\n"
        f"sys.argv = ['opeb', *{args!r}]\n"
        "from opeb_cli.app import main\n"
        "main()\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=cwd
    )


@pytest.mark.parametrize("args", [["--help"], ["presets", "list"], ["envs", "list"]])
def test_listing_commands_work_without_jax_or_torch(args: list[str], tmp_path: Path) -> None:
    done = run_without_jax_or_torch(args, tmp_path)
    assert done.returncode == 0, done.stderr
    assert "four-rooms" in done.stdout or "train" in done.stdout


def test_train_without_jax_says_how_to_install_it(tmp_path: Path) -> None:
    done = run_without_jax_or_torch(["train", "--preset", "smoke"], tmp_path)
    assert done.returncode == 2
    assert done.stderr.strip() == (
        "error: backend 'jax' needs 'jax', which is not installed; "
        "install it with: pip install -e '.[jax]'"
    )
    assert list(tmp_path.iterdir()) == []


def test_train_writes_config_metrics_and_checkpoint(runner, workdir, fake_backend) -> None:
    result = runner.invoke(app, [*SMOKE, "--out", "run", "--seed", "4"])
    assert result.exit_code == 0, result.output
    run = workdir / "run"
    config = Config.model_validate(yaml.safe_load((run / "config.yaml").read_text()))
    assert config == fake_backend.seen[0]
    assert (config.seed, config.budget.updates) == (4, SMOKE_UPDATES)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    expected = list(range(SMOKE_LOG_EVERY, SMOKE_UPDATES + 1, SMOKE_LOG_EVERY))
    assert [row["updates"] for row in rows] == expected
    assert rows[0]["kl_replay"] is None and rows[0]["skill_side"] == 1.0
    checkpoint = load_checkpoint(run / "run.ckpt")
    assert checkpoint.meta["env"] == "four-rooms" and checkpoint.meta["backend"] == "jax"
    assert checkpoint.meta["estimator"] == "pathwise"
    assert checkpoint.counters["updates"] == SMOKE_UPDATES
    assert Config.model_validate(checkpoint.config) == config
    assert f"checkpoint: {Path('run') / 'run.ckpt'}" in result.stdout
    assert f"update {SMOKE_LOG_EVERY}/{SMOKE_UPDATES}" in result.stdout
    again = runner.invoke(app, ["train", "--config", "run/config.yaml", "--out", "again"])
    assert again.exit_code == 0, again.output
    assert fake_backend.seen[1] == config


def test_train_default_run_folder_is_named_for_env_and_estimator(
    runner, workdir, fake_backend, monkeypatch
) -> None:
    monkeypatch.setenv("OPEB_RUNS_DIR", str(workdir / "elsewhere"))
    result = runner.invoke(app, [*SMOKE, "--set", "estimator=per-parameter"])
    assert result.exit_code == 0, result.output
    (run,) = (workdir / "elsewhere").iterdir()
    assert run.name.startswith("four-rooms-per-parameter-")
    assert (run / "run.ckpt").exists()


def test_train_stops_when_the_time_budget_runs_out(runner, workdir, fake_backend) -> None:
    fake_backend.step = lambda hooks, update: time.sleep(0.02)
    result = runner.invoke(app, [*SMOKE, "--set", "budget.seconds=0.05", "--out", "run"])
    assert result.exit_code == 0, result.output
    assert "stopped early: the time budget of 0.05 s ran out" in result.stdout
    assert load_checkpoint(workdir / "run" / "run.ckpt").counters["updates"] < SMOKE_UPDATES


def test_first_ctrl_c_stops_training_and_still_checkpoints(runner, workdir, fake_backend) -> None:
    def interrupt_at_update_3(hooks, update: int) -> None:
        if update == 3:
            os.kill(os.getpid(), signal.SIGINT)

    fake_backend.step = interrupt_at_update_3
    result = runner.invoke(app, [*SMOKE, "--out", "run"])
    assert result.exit_code == 130, result.output
    assert "Ctrl-C: stopping after this update" in result.stdout
    assert f"continue with: opeb train --resume {Path('run')}" in result.stdout
    assert load_checkpoint(workdir / "run" / "run.ckpt").counters["updates"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_quick_eval_hook_scores_the_skillset_in_the_arrays(
    runner, workdir, fake_backend, monkeypatch
) -> None:
    calls = []

    def quick(skillset, samples: int, seed: int, backend: str, fit: str) -> evaluation.EvalResult:
        calls.append((skillset.env.name, skillset.theta.shape, samples, seed, backend, fit))
        return fake_result(samples)

    monkeypatch.setattr(evaluation, "quick_evaluate", quick)
    answers = []
    fake_backend.step = lambda hooks, update: answers.append(hooks.quick_eval(fake_backend.arrays))
    result = runner.invoke(app, [*SMOKE, "--set", "budget.updates=1", "--out", "run"])
    assert result.exit_code == 0, result.output
    samples = SMOKE_CONFIG.logging.quick_eval_samples
    assert calls == [("four-rooms", (250,), samples, 0, "jax", "default")]
    assert answers == [{"quick_nats": 2.5, "quick_stderr": 0.1}]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--env", "nowhere"], ["unknown environment 'nowhere'", "four-rooms"]),
        (["--preset", "nope"], ["unknown preset 'nope'", "smoke"]),
        (["--backend", "tf"], ["'backend'", "'jax' or 'torch'"]),
        (["--set", "reward.nope=1"], ["unknown config key 'reward.nope'", "batch"]),
        (["--set", "reward.batch=many"], ["'reward.batch'", "valid integer"]),
        (["--set", "reward.batch=0"], ["'reward.batch'", "greater than or equal to 1"]),
        (["--set", "reward.batch"], ["expected key.path=value"]),
        (["--set", "estimator=magic"], ["'estimator'", "'pathwise', 'per-parameter' or 'paper'"]),
        (["--seed", "-1"], ["'seed'", "greater than or equal to 0"]),
        (["--config", "missing.yaml"], ["config file 'missing.yaml' does not exist"]),
    ],
)
def test_train_bad_input_is_one_line_and_writes_nothing(
    runner, workdir, fake_backend, args: list[str], expected: list[str]
) -> None:
    result = runner.invoke(app, ["train", "--backend", "jax", *args])
    assert_one_line_error(result, *expected)
    assert list(workdir.iterdir()) == []
    assert fake_backend.seen == []


def test_train_unknown_key_in_config_file(runner, workdir, fake_backend) -> None:
    (workdir / "run.yaml").write_text("policy:\n  widths: [8]\n")
    result = runner.invoke(app, ["train", "--config", "run.yaml"])
    assert_one_line_error(result, "unknown config key 'policy.widths'", "hidden")
    assert sorted(path.name for path in workdir.iterdir()) == ["run.yaml"]


def test_train_scientific_notation_in_config_file_and_set(runner, workdir, fake_backend) -> None:
    (workdir / "run.yaml").write_text("reward:\n  lr: 1e-3\n")
    result = runner.invoke(
        app, [*SMOKE, "--config", "run.yaml", "--set", "policy.lr=2e-3", "--out", "run"]
    )
    assert result.exit_code == 0, result.output
    written = yaml.safe_load((workdir / "run" / "config.yaml").read_text())
    assert (written["reward"]["lr"], written["policy"]["lr"]) == (0.001, 0.002)


def test_train_refuses_a_run_folder_that_holds_a_run(runner, workdir, fake_backend) -> None:
    (workdir / "run").mkdir()
    (workdir / "run" / "run.ckpt").write_bytes(b"old")
    result = runner.invoke(app, [*SMOKE, "--out", "run"])
    assert_one_line_error(result, "run folder 'run' already exists and is not empty")
    assert (workdir / "run" / "run.ckpt").read_bytes() == b"old"


def test_eval_prints_the_table_and_writes_eval_json(
    runner, make_checkpoint, monkeypatch
) -> None:
    monkeypatch.setattr(evaluation, "score_samples", fake_score)
    path = make_checkpoint()
    result = runner.invoke(app, ["eval", str(path), "--samples", "100"])
    assert result.exit_code == 0, result.output
    for text in ("2.500 ± 0.100", "12.2", "192", "960", "jax", "four-rooms"):
        assert text in result.stdout
    report = json.loads((path.parent / "eval.json").read_text())
    assert (report["nats"], report["samples"], report["checkpoint"]) == (2.5, 100, str(path))


def test_eval_json_prints_exactly_one_object(runner, make_checkpoint, monkeypatch) -> None:
    monkeypatch.setattr(evaluation, "score_samples", fake_score)
    path = make_checkpoint()
    result = runner.invoke(app, ["eval", str(path.parent), "--json", "--seed", "3"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report) == {
        "nats", "stderr", "exp_nats", "h_z", "h_z_given_sn", "nats_per_coordinate",
        "skills_executed",
        "primitive_steps", "train_seconds", "backend", "eval_backend", "devices", "env", "seed",
        "samples", "checkpoint", "fit", "fit_steps", "best_step", "blend_colours",
        "uniform_weight", "provenance",
    }
    assert (report["seed"], report["skills_executed"], report["train_seconds"]) == (3, 192, 1.5)


def test_eval_dump_writes_the_samples_file(runner, make_checkpoint, monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(evaluation, "score_samples", fake_score)
    dump = tmp_path / "samples.npz"
    result = runner.invoke(
        app, ["eval", str(make_checkpoint()), "--samples", "50", "--dump", str(dump), "--json"]
    )
    assert result.exit_code == 0, result.output
    with np.load(dump, allow_pickle=False) as samples:
        assert samples["z"].shape == (50, 2) and samples["a"].shape == (50, 10)
        assert samples["s_n"].shape == (50, 2) and str(samples["env"]) == "four-rooms"


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda folder: folder / "missing.ckpt", "does not exist"),
        (lambda folder: folder, "is a folder without a run.ckpt"),
        (lambda folder: random_bytes(folder / "noise.ckpt"), "is not an opeb checkpoint"),
    ],
)
def test_eval_bad_checkpoint_is_one_line(
    runner, tmp_path, make: Callable[[Path], Path], expected: str
) -> None:
    result = runner.invoke(app, ["eval", str(make(tmp_path))])
    assert_one_line_error(result, expected)
    assert not (tmp_path / "eval.json").exists()


def test_viz_entropies_uses_the_latest_run(
    runner, workdir, make_checkpoint, monkeypatch
) -> None:
    drawn = []

    def draw(skillset, out_path: Path, seed: int) -> Path:
        drawn.append((Path(out_path), seed))
        return Path(out_path)

    fake_plots = types.SimpleNamespace(draw_entropies=draw)
    monkeypatch.setitem(sys.modules, "opeb_cli.plots", fake_plots)
    monkeypatch.setattr(opeb_cli, "plots", fake_plots, raising=False)
    make_checkpoint("runs/old")
    latest = make_checkpoint("runs/new")
    os.utime(workdir / "runs/old/run.ckpt", (0, 0))
    result = runner.invoke(app, ["viz", "entropies", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert f"using the latest run: {Path('runs/new/run.ckpt')}" in result.stdout
    assert drawn == [(Path("runs/new/entropies.png"), 2)]
    assert latest.exists()


def test_viz_entropies_without_runs_is_one_line(runner, workdir) -> None:
    result = runner.invoke(app, ["viz", "entropies"])
    assert_one_line_error(result, "no finished run", "in 'runs'")


def test_presets_list_shows_every_preset(runner) -> None:
    result = runner.invoke(app, ["presets", "list"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for text in ("smoke", "four-rooms-per-parameter", "per-parameter", "490", "2000 updates"):
        assert text in result.stdout


def test_presets_show_prints_the_resolved_config(runner) -> None:
    result = runner.invoke(app, ["presets", "show", "smoke"])
    assert result.exit_code == 0, result.output
    config = Config.model_validate(yaml.safe_load(result.stdout))
    assert config.budget.updates == SMOKE_UPDATES and config.reward.lr == Config().reward.lr


def test_presets_show_unknown_is_one_line(runner) -> None:
    assert_one_line_error(runner.invoke(app, ["presets", "show", "nope"]), "smoke")


def test_envs_list_shows_sizes(runner) -> None:
    result = runner.invoke(app, ["envs", "list"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "four-rooms" in result.stdout and "10" in result.stdout


@pytest.mark.slow
def test_smoke_preset_trains_and_evaluates_with_the_real_jax_backend(
    runner, workdir, short_fits
) -> None:
    # The session's tiny smoke run (its update is compiled once for all of them), with a quick
    # evaluation at its last update.
    pytest.importorskip("jax")
    quick = ["--set", "logging.quick_eval_every=24"]
    result = runner.invoke(app, [*TINY_RUN, *quick, "--out", "run"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (workdir / "run" / "metrics.jsonl").open()]
    assert rows[-1]["updates"] == 24 and np.isfinite(rows[-1]["quick_nats"])
    result = runner.invoke(app, ["eval", "run", "--samples", "500", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert np.isfinite(report["nats"]) and report["skills_executed"] == (
        24 * SMOKE_CONFIG.interaction.skills_per_phase
    )


def test_eval_says_when_the_posterior_was_scored_mixed_with_the_uniform(
    runner, make_checkpoint, monkeypatch
) -> None:
    import dataclasses

    def mixed(z: np.ndarray, *args, **kwargs) -> evaluation.EvalResult:
        return dataclasses.replace(fake_result(len(z)), uniform_weight=0.001)

    monkeypatch.setattr(evaluation, "score_samples", mixed)
    path = make_checkpoint()
    table = runner.invoke(app, ["eval", str(path.parent)])
    assert table.exit_code == 0, table.output
    assert "uniform at 0.001" in " ".join(table.output.split())
    report = json.loads(runner.invoke(app, ["eval", str(path.parent), "--json"]).stdout)
    assert report["uniform_weight"] == 0.001
