"""``opeb report``: the Table-1 markdown, the interactions ratios, gathering runs, the plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from opeb_cli import report
from opeb_cli.app import app
from opeb_cli.checkpoint import Checkpoint, save_checkpoint
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError


def result(algo: str, seed: int, nats: float, skills: int, curve=()) -> report.RunResult:
    return report.RunResult(
        env="four-rooms", algo=algo, seed=seed, run_dir=f"runs/{algo}/{seed}", nats=nats,
        stderr=0.01, samples=1000, updates=10, skills_executed=skills,
        primitive_steps=5 * skills, train_seconds=1.0, curve=list(curve),
    )  # fmt: skip


def test_table_holds_mean_and_std_over_seeds_with_interactions() -> None:
    rng = np.random.default_rng(0)
    opeb_nats, eb_nats = rng.normal(6, 0.2, 3), rng.normal(5, 0.3, 3)
    results = [result("opeb", s, float(n), 1000) for s, n in enumerate(opeb_nats)]
    results += [result("eb", s, float(n), 2_000_000) for s, n in enumerate(eb_nats)]
    table = report.table_markdown(results)
    header, _, row = table.splitlines()[:3]
    assert header == "| task | OPEB | EB |"
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[0] == "`four-rooms`"
    assert cells[1].startswith(f"{opeb_nats.mean():.2f} ± {opeb_nats.std():.2f} (1k skills, 5k")
    assert cells[2].startswith(f"{eb_nats.mean():.2f} ± {eb_nats.std():.2f} (2M skills, 10M")
    assert "EB / OPEB skills executed in training: 2M / 1k = 2e+03" in table


def test_skills_to_reach_reads_the_curve_and_the_final_evaluation() -> None:
    runs = [
        result("eb", 0, 5.0, 400, [(100, 1.0), (200, 4.5), (300, 3.0)]),
        result("eb", 1, 5.0, 400, [(100, 4.6), (200, 4.0)]),
    ]
    assert report.skills_to_reach(runs, 4.5) == pytest.approx(150.0)
    assert report.skills_to_reach(runs, 4.9) == pytest.approx(400.0)
    assert report.skills_to_reach(runs, 5.1) is None
    table = report.table_markdown([*runs, result("opeb", 0, 4.5, 50, [(10, 2.0), (30, 4.5)])])
    assert "to first reach 4.50 nats (reached by every seed of both): 150 / 30 = 5." in table


def test_update_budgets_parse_and_refuse_bad_input() -> None:
    assert report.parse_updates(["eb=7"])["eb"] == 7
    assert report.parse_updates([])["opeb"] == report.REPORT_UPDATES["opeb"]
    for bad in ("eb", "eb=0", "ppo=3", "eb=x"):
        with pytest.raises(ConfigError):
            report.parse_updates([bad])


def fake_run(folder: Path, algo: str, seed: int, nats: float, skills: int) -> None:
    config = Config.model_validate({"algo": algo, "seed": seed})
    counters = {"updates": 4, "skills_executed": skills, "primitive_steps": 5 * skills,
                "train_seconds": 2.0}  # fmt: skip
    meta = {"config": config.model_dump(mode="json"), "env": config.env, "backend": "jax",
            "algo": algo, "estimator": config.estimator, "counters": counters}  # fmt: skip
    save_checkpoint(folder / "run.ckpt", Checkpoint(meta, {"policy.theta": np.zeros(3)}))
    (folder / "eval.json").write_text(json.dumps({"nats": nats, "stderr": 0.02, "samples": 500}))
    lines = [{"updates": 2, "skills_executed": skills // 2, "quick_nats": nats / 2},
             {"updates": 4, "skills_executed": skills}]  # fmt: skip
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in lines))


def test_report_gathers_run_folders_and_writes_table_data_and_plot(runner, tmp_path) -> None:
    found = tmp_path / "found"
    for seed, nats in enumerate((5.5, 6.5)):
        fake_run(found / f"opeb-{seed}", "opeb", seed, nats, 1000)
        fake_run(found / f"vic-{seed}", "vic", seed, nats - 5, 40_000)
    out = tmp_path / "report"
    result = runner.invoke(app, ["report", "--from", str(found), "--samples", "500",
                                 "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    table = (out / "table.md").read_text()
    assert "| `four-rooms` | 6.00 ± 0.50 (1k skills, 5k steps, 2 seeds) | 1.00 ± 0.50 (40k" in table
    data = json.loads((out / "results.json").read_text())
    assert sorted((row["algo"], row["seed"]) for row in data) == [
        ("opeb", 0),
        ("opeb", 1),
        ("vic", 0),
        ("vic", 1),
    ]
    assert data[0]["curve"] == [[500, pytest.approx(data[0]["nats"] / 2)]]
    png = (out / "nats-vs-interactions.png").read_bytes()
    assert png.startswith(b"\x89PNG")


def test_report_bad_input_is_one_line(runner, tmp_path) -> None:
    for args in (
        ["report", "--algo", "ppo", "--out", str(tmp_path / "a")],
        ["report", "--updates", "eb=-1", "--out", str(tmp_path / "b")],
        ["report", "--from", str(tmp_path / "missing"), "--out", str(tmp_path / "c")],
        ["report", "--from", str(tmp_path), "--out", str(tmp_path / "d")],
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert result.output.startswith("error: ") and result.output.count("\n") == 1
