"""``--backend torch`` through the command line, and checkpoints crossing between the backends.

A run trained with torch is evaluated and drawn with JAX (the other direction, from the JAX
learners ``test_parity.py`` compiles anyway, is there); ``eval`` and ``viz`` default to the
backend that trained the checkpoint.
The posterior fit is shortened (``score_samples`` with 200 steps) to keep these tests quick.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jax")
pytest.importorskip("torch")

from test_cli import assert_one_line_error, run_without_jax_or_torch  # noqa: E402

from opeb_cli.app import app  # noqa: E402
from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

TRAIN = ["train", "--preset", "smoke", "--set", "logging.checkpoint_every=1000"]


@pytest.fixture
def eager_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")


def evaluate(runner, run: Path, *args: str) -> dict:
    result = runner.invoke(app, ["eval", str(run), "--samples", "1000", "--json", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def draw(runner, run: Path, backend: str) -> Path:
    out = run / f"entropies-{backend}.png"
    result = runner.invoke(app, ["viz", "entropies", str(run), "--backend", backend,
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000
    return out


def test_torch_run_is_evaluated_and_drawn_with_jax(
    runner, workdir, short_fits, eager_torch
) -> None:
    result = runner.invoke(app, [*TRAIN, "--backend", "torch", "--set", "budget.updates=20",
                                 "--out", "run"])
    assert result.exit_code == 0, result.output
    checkpoint = load_checkpoint(workdir / "run")
    assert checkpoint.meta["backend"] == "torch" and checkpoint.counters["updates"] == 20
    assert checkpoint.counters["devices"].startswith("1 x cpu")
    native = evaluate(runner, workdir / "run")
    crossed = evaluate(runner, workdir / "run", "--backend", "jax")
    assert (native["backend"], native["eval_backend"]) == ("torch", "torch")
    assert (crossed["backend"], crossed["eval_backend"]) == ("torch", "jax")
    assert native["skills_executed"] == crossed["skills_executed"] == 20 * 64
    assert abs(native["nats"] - crossed["nats"]) < 0.5
    draw(runner, workdir / "run", "jax")


def test_torch_run_resumes_under_torch(runner, workdir, eager_torch) -> None:
    args = ["train", "--preset", "smoke", "--backend", "torch", "--set", "budget.updates=4",
            "--set", "logging.checkpoint_every=2", "--set", "logging.log_every=1"]
    assert runner.invoke(app, [*args, "--out", "run"]).exit_code == 0
    result = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=6"])
    assert result.exit_code == 0, result.output
    checkpoint = load_checkpoint(workdir / "run")
    assert checkpoint.counters["updates"] == 6 and checkpoint.meta["backend"] == "torch"
    lines = (workdir / "run" / "metrics.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    assert [row["updates"] for row in rows] == [1, 2, 3, 4, 5, 6]


def test_policies_run_alike_on_numpy_jax_and_torch(make_checkpoint) -> None:
    from backends.arrays import on_backend

    skillset = Skillset.from_checkpoint(load_checkpoint(make_checkpoint()))
    z = skillset.sample_skills(np.random.default_rng(1), 100)
    for backend in ("jax", "torch"):
        np.testing.assert_allclose(on_backend(skillset, backend).actions(z), skillset.actions(z),
                                   atol=1e-6)


def test_eval_unknown_backend_is_one_line(runner, make_checkpoint) -> None:
    result = runner.invoke(app, ["eval", str(make_checkpoint()), "--backend", "tf"])
    assert_one_line_error(result, "unknown backend 'tf'", "jax, torch")


INSTALL = "which is not installed; install it with: pip install -e '.[torch]'"


@pytest.mark.parametrize(
    ("args", "needs"),
    [
        (["train", "--preset", "smoke", "--backend", "torch"], "backend 'torch' needs 'torch'"),
        (["eval", "trained/run.ckpt", "--samples", "100", "--backend", "torch"],
         "evaluating with 'torch' needs 'torch'"),
        (["viz", "entropies", "trained/run.ckpt", "--backend", "torch"],
         "backend 'torch' needs 'torch'"),
    ],
    ids=["train", "eval", "viz"],
)
def test_torch_commands_without_torch_say_how_to_install_it(
    args: list[str], needs: str, make_checkpoint, tmp_path: Path
) -> None:
    make_checkpoint()
    done = run_without_jax_or_torch(args, tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == f"error: {needs}, {INSTALL}"
