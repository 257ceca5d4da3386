"""``opeb train --tensorboard``: event files that TensorBoard's own reader reads back."""

from __future__ import annotations

import json
import math
import sys

import pytest

import presets
from opeb_cli.app import app
from opeb_cli.config import Config

SMOKE = ["train", "--preset", "smoke", "--backend", "jax", "--set", "budget.updates=20",
         "--set", "logging.log_every=5"]


def read_events(folder):
    """The event files under ``folder``, read by TensorBoard itself (skipped without it)."""
    reader = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    accumulator = reader.EventAccumulator(str(folder))
    accumulator.Reload()
    return accumulator


def test_tensorboard_holds_every_metric_the_config_and_the_quick_nats(
    runner, workdir, fake_backend
) -> None:
    pytest.importorskip("tensorboardX")

    def quick_check(hooks, update: int) -> None:
        if update == 10:
            hooks.record({"updates": update, "quick_nats": 2.25, "quick_stderr": 0.5})

    fake_backend.step = quick_check
    result = runner.invoke(app, [*SMOKE, "--out", "run", "--tensorboard"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (workdir / "run" / "metrics.jsonl").open()]
    events = read_events(workdir / "run" / "tensorboard")
    scalars = set(events.Tags()["scalars"])
    expected: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        for key, value in row.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                expected.setdefault(key, []).append((row["updates"], float(value)))
    assert {"reward", "skill_side", "updates", "quick_nats", "quick_stderr"} <= set(expected)
    assert scalars == set(expected)
    for key, points in expected.items():
        logged = [(event.step, event.value) for event in events.Scalars(key)]
        assert [step for step, _ in logged] == [step for step, _ in points], key
        for (_, got), (_, want) in zip(logged, points):
            assert math.isclose(got, want, rel_tol=1e-6), key
    assert [(e.step, e.value) for e in events.Scalars("quick_nats")] == [(10, 2.25)]
    assert "kl_replay" not in scalars  # NaN in every row (null in metrics.jsonl): not logged
    hparams = events.PluginTagToContent("hparams")
    assert "_hparams_/session_start_info" in hparams
    start = hparams["_hparams_/session_start_info"]
    assert b"budget.updates" in start and b"policy.hidden" in start
    config_text = events.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "quick_eval_every" in config_text


def test_tensorboard_without_the_package_is_one_line(runner, workdir, fake_backend, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    result = runner.invoke(app, [*SMOKE, "--out", "run", "--tensorboard"])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip() == (
        "error: --tensorboard needs 'tensorboardX', which is not installed; "
        "install it with: pip install -e '.[tensorboard]'"
    )
    assert not (workdir / "run").exists() and fake_backend.seen == []


def test_the_smoke_preset_records_at_least_two_quick_checks() -> None:
    config = Config.model_validate(presets.load("smoke"))
    assert config.budget.updates // config.logging.quick_eval_every >= 2
