"""Provenance: ``opeb --version``, ``RUN/run.json``, the checkpoint's meta and ``eval.json``."""

from __future__ import annotations

import json
import sys
from datetime import datetime
from importlib import metadata
from pathlib import Path

import numpy as np

import opeb_cli
from opeb_cli import evaluation, provenance
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint

SMOKE = ["train", "--preset", "smoke", "--backend", "jax", "--set", "budget.updates=20"]
REPO = Path(__file__).resolve().parents[1]


def whole(score):
    """A fake of ``evaluation.evaluate`` (result and samples) from one of the result alone."""
    return lambda skillset, samples, seed, backend, *rest: (
        score(skillset, samples, seed, backend), None
    )


def check_record(record: dict) -> None:
    """A provenance record names opeb's and NumPy's versions, the platform, the command, a time."""
    versions = record["versions"]
    assert versions["opeb"] == opeb_cli.__version__
    assert versions["numpy"] == metadata.version("numpy") == np.__version__
    assert versions["python"] == ".".join(map(str, sys.version_info[:3]))
    assert isinstance(record["platform"], str) and record["platform"]
    assert isinstance(record["command"], list)
    assert datetime.fromisoformat(record["started"]).utcoffset().total_seconds() == 0
    assert set(record["git"]) == {"commit", "dirty"}


def test_version_prints_opeb_and_framework_versions(runner) -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == f"opeb {opeb_cli.__version__}"
    assert f"numpy {np.__version__}" in lines
    for name in ("python", "jax", "jaxlib", "torch"):
        assert any(line.startswith(f"{name} ") for line in lines), name


def test_a_missing_package_is_none_not_an_error() -> None:
    assert provenance.package_version("surely-not-an-installed-package") is None


def test_git_state_of_a_checkout_and_of_a_plain_folder(tmp_path: Path) -> None:
    assert provenance.git_state(tmp_path) == {"commit": None, "dirty": None}
    if (REPO / ".git").exists():
        state = provenance.git_state(REPO)
        assert len(state["commit"]) == 40 and isinstance(state["dirty"], bool)


def test_train_and_eval_record_where_they_came_from(
    runner, workdir, fake_backend, monkeypatch
) -> None:
    monkeypatch.setattr(sys, "argv", ["opeb", *SMOKE, "--out", "run"])
    result = runner.invoke(app, [*SMOKE, "--out", "run"])
    assert result.exit_code == 0, result.output
    run = workdir / "run"
    record = json.loads((run / "run.json").read_text())
    check_record(record)
    assert record["command"] == ["opeb", *SMOKE, "--out", "run"]
    meta = load_checkpoint(run).meta
    assert meta["provenance"] == record

    result = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=30"])
    assert result.exit_code == 0, result.output
    resumed = json.loads((run / "run.json").read_text())
    assert resumed["started"] == record["started"] and len(resumed["resumes"]) == 1
    check_record(resumed["resumes"][0])
    assert load_checkpoint(run).meta["provenance"] == resumed["resumes"][0]

    def fake_evaluate(skillset, samples, seed, backend):
        return evaluation.EvalResult(
            nats=1.0, stderr=0.1, exp_nats=float(np.e), h_z=0.0, h_z_given_sn=-1.0,
            samples=samples, seed=seed, fit_steps=10, best_step=10,
        )

    monkeypatch.setattr(evaluation, "evaluate", whole(fake_evaluate))
    result = runner.invoke(app, ["eval", "run", "--samples", "100"])
    assert result.exit_code == 0, result.output
    report = json.loads((run / "eval.json").read_text())
    assert report["nats"] == 1.0
    check_record(report["provenance"])


def test_shell_completion_is_offered(runner) -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0, result.output
    assert "--install-completion" in result.stdout and "--show-completion" in result.stdout
