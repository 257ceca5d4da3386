"""Real training on a Gymnasium environment: each backend runs the adapter on the host."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from opeb_cli import evaluation  # noqa: E402
from opeb_cli.app import app  # noqa: E402
from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

PENDULUM = "gym:Pendulum-v1?n=3&skill_dim=1"
UPDATES, SKILLS = 3, 32


@pytest.mark.parametrize(
    "backend", [pytest.param("jax", marks=[pytest.mark.slow, pytest.mark.long]), "torch"]
)
def test_a_backend_trains_on_a_gymnasium_environment_and_counts_every_step(
    backend: str, runner, workdir, monkeypatch
) -> None:
    pytest.importorskip(backend)
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")
    out = workdir / backend
    trained = runner.invoke(app, [
        "train", "--env", PENDULUM, "--preset", "smoke", "--backend", backend,
        "--set", f"budget.updates={UPDATES}", "--set", f"interaction.skills_per_phase={SKILLS}",
        "--set", "logging.log_every=1", "--out", str(out),
    ])
    assert trained.exit_code == 0, trained.output
    checkpoint = load_checkpoint(out)
    assert checkpoint.meta["env"] == PENDULUM
    counters = checkpoint.counters
    assert counters["skills_executed"] == UPDATES * SKILLS
    assert counters["primitive_steps"] == UPDATES * SKILLS * 3
    records = [json.loads(line) for line in (out / "metrics.jsonl").open()]
    assert [record["updates"] for record in records] == list(range(1, UPDATES + 1))
    samples = evaluation.collect_samples(Skillset.from_checkpoint(checkpoint), 100, seed=0)
    assert samples.s_n.shape == (100, 3) and np.all(np.isfinite(samples.s_n))
    assert len(np.unique(samples.s_n[:, 2])) > 50  # distinct skills end in distinct states

    resumed = runner.invoke(
        app, ["train", "--resume", str(out), "--set", f"budget.updates={UPDATES + 1}"]
    )
    assert resumed.exit_code == 0, resumed.output
    assert load_checkpoint(out).counters["skills_executed"] == (UPDATES + 1) * SKILLS


def test_the_default_run_folder_of_a_spec_is_a_plain_name(monkeypatch, tmp_path) -> None:
    from opeb_cli.resolve import resolve_config
    from opeb_cli.training import default_run_dir

    monkeypatch.setenv("OPEB_RUNS_DIR", str(tmp_path))
    config = resolve_config(PENDULUM, "smoke", None, [], None, None)
    name = default_run_dir(config).name
    assert name.startswith("gym-Pendulum-v1-n-3-skill_dim-1-pathwise-"), name
    assert not set(name) & set("?&=:/")
