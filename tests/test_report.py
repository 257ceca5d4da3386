"""``opeb report``: the Table-1 markdown, the interactions ratios, gathering runs, the plot."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from opeb_cli import posterior_fit, report
from opeb_cli.app import app
from opeb_cli.checkpoint import Checkpoint, save_checkpoint
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError

DEFAULT_FIT = posterior_fit.DEFAULT.summary()  # what an eval.json of the default fit records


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
    # the sample standard deviation over seeds (ddof=1), as in opeb_cli.stats
    opeb_std, eb_std = opeb_nats.std(ddof=1), eb_nats.std(ddof=1)
    assert cells[1].startswith(f"{opeb_nats.mean():.2f} ± {opeb_std:.2f} (1k skills, 5k")
    assert cells[2].startswith(f"{eb_nats.mean():.2f} ± {eb_std:.2f} (2M skills, 10M")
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


def fake_run(
    folder: Path, algo: str, seed: int, nats: float, skills: int, **keys: object
) -> None:
    config = Config.model_validate({"algo": algo, "seed": seed, **keys})
    counters = {"updates": 4, "skills_executed": skills, "primitive_steps": 5 * skills,
                "train_seconds": 2.0}  # fmt: skip
    meta = {"config": config.model_dump(mode="json"), "env": config.env, "backend": "jax",
            "algo": algo, "estimator": config.estimator, "counters": counters}  # fmt: skip
    # each run its own parameters (the same for the same seed, skills and nats)
    theta = np.random.default_rng([seed, skills, round(abs(nats) * 1000)]).normal(size=3)
    save_checkpoint(folder / "run.ckpt", Checkpoint(meta, {"policy.theta": theta}))
    evaluated = {"nats": nats, "stderr": 0.02, "samples": 500, "fit": DEFAULT_FIT}
    (folder / "eval.json").write_text(json.dumps(evaluated))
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
    assert "| `four-rooms` | 6.00 ± 0.71 (1k skills, 5k steps, 2 seeds) | 1.00 ± 0.71 (40k" in table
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


def test_report_counts_a_copied_run_once_and_warns(runner, tmp_path) -> None:
    import shutil

    found = tmp_path / "found"
    for seed, nats in enumerate((5.0, 6.0, 7.0)):
        fake_run(found / f"opeb-{seed}", "opeb", seed, nats, 1000)
    shutil.copytree(found / "opeb-1", found / "zz-copy-of-1")  # the same checkpoint, renamed
    out = tmp_path / "report"
    result = runner.invoke(app, ["report", "--from", str(found), "--samples", "500",
                                 "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"warning: {found / 'zz-copy-of-1'} holds the same checkpoint as {found / 'opeb-1'}" in (
        result.stderr
    )
    data = json.loads((out / "results.json").read_text())
    assert sorted(row["run_dir"] for row in data) == [str(found / f"opeb-{s}") for s in range(3)]
    assert "| `four-rooms` | 6.00 ± 1.00 (1k skills, 5k steps, 3 seeds) |" in (
        out / "table.md"
    ).read_text()


def test_fingerprint_follows_the_arrays_not_the_folder(tmp_path) -> None:
    fake_run(tmp_path / "a", "opeb", 0, 5.0, 1000)
    fake_run(tmp_path / "b", "opeb", 0, 5.0, 1000)  # same arrays, written separately
    fake_run(tmp_path / "c", "opeb", 1, 5.0, 1000)
    prints = [report.fingerprint(tmp_path / name) for name in "abc"]
    assert prints[0] == prints[1] != prints[2]


def test_report_groups_by_config_without_the_seed_and_prints_the_statistics(
    runner, tmp_path
) -> None:
    found = tmp_path / "found"
    for seed, nats in enumerate((5.0, 6.0, 7.0, 8.0)):
        fake_run(found / f"short-{seed}", "opeb", seed, nats, 1000)
    for seed, nats in enumerate((1.0, 2.0)):
        fake_run(found / f"long-{seed}", "opeb", seed, nats, 1000, budget={"updates": 7})
    out = tmp_path / "report"
    result = runner.invoke(app, ["report", "--from", str(found), "--samples", "500",
                                 "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    table = (out / "table.md").read_text()
    # sorted folders: long-* come first, so the budget of 7 updates is config 1
    assert "| `four-rooms` (config 1) | 1.50 ± 0.71 (1k skills, 5k steps, 2 seeds) |" in table
    assert "| `four-rooms` (config 2) | 6.50 ± 1.29 (1k skills, 5k steps, 4 seeds) |" in table
    assert "- `four-rooms` (config 2), OPEB: differs from config 1 in budget.updates 7 -> " in table
    statistics = json.loads((out / "statistics.json").read_text())
    assert [(row["config"], row["training_seeds"]) for row in statistics] == [
        (1, [0, 1]),
        (2, [0, 1, 2, 3]),
    ]
    second = statistics[1]
    assert (second["mean"], second["worst"], second["worst_seed"]) == (6.5, 5.0, 0)
    assert second["iqm"] == pytest.approx(6.5)  # the middle two of 5, 6, 7, 8
    assert second["std"] == pytest.approx(np.std([5, 6, 7, 8], ddof=1))
    low, high = second["ci_mean"]
    assert 5.0 <= low < 6.5 < high <= 8.0
    assert f"| `four-rooms` (config 2) | OPEB | 4 | 6.50 ± 1.29 | 5.00 (0) | 6.50 | [{low:.2f}" in (
        table
    )
    assert "IQM" in result.stdout and "95% CI of the mean" in result.stdout


def test_seeds_of_one_recipe_group_together_across_description_and_unread_sections() -> None:
    """A preset's prose, keys added since a run was trained (at their defaults) and the
    ``paper`` section (never read by the other estimators) do not split one recipe's seeds;
    anything the run computes from does, and so does ``paper`` for the paper estimator."""
    base = Config.model_validate({"seed": 0}).model_dump(mode="json")
    older = {key: value for key, value in base.items() if key != "paper"}
    older["policy"] = {k: v for k, v in base["policy"].items() if k != "centre_outputs"}
    reworded = {**base, "seed": 3, "description": "the same recipe, other words"}
    assert report.config_id(base) == report.config_id(older) == report.config_id(reworded)
    other_budget = {**base, "budget": {**base["budget"], "updates": 7}}
    assert report.config_id(other_budget) != report.config_id(base)
    paper = Config.model_validate({"estimator": "paper"}).model_dump(mode="json")
    paper_noisier = {**paper, "paper": {**paper["paper"], "noise": 0.5}}
    assert report.config_id(paper_noisier) != report.config_id(paper)


def test_an_evaluation_by_another_fit_is_scored_again_by_the_default(
    tmp_path, monkeypatch
) -> None:
    from rich.console import Console

    from opeb_cli import evaluation

    fake_run(tmp_path / "run", "opeb", 0, 5.0, 100)
    legacy = {"nats": 4.0, "stderr": 0.02, "samples": 50_000, "fit": {"name": "legacy"}}
    (tmp_path / "run" / "eval.json").write_text(json.dumps(legacy))
    calls = []

    class Scored:
        def summary(self) -> dict:
            return {"nats": 6.0, "stderr": 0.01, "samples": 50_000, "fit": DEFAULT_FIT}

    skillset = SimpleNamespace(env=SimpleNamespace(name="four-rooms"))
    monkeypatch.setattr("opeb_cli.skillset.Skillset.from_checkpoint", lambda ckpt: skillset)
    monkeypatch.setattr(
        evaluation, "evaluate_skillset", lambda *args, **kw: calls.append(args) or Scored()
    )
    found = report.ensure_evaluated(tmp_path / "run", 50_000, Console(quiet=True))
    assert len(calls) == 1 and found["nats"] == 6.0 and found["fit"]["name"] == "default"
    # the default's own evaluation is then used as it is
    assert report.ensure_evaluated(tmp_path / "run", 50_000, Console(quiet=True))["nats"] == 6.0
    assert len(calls) == 1
    # an evaluation by an earlier version's default (same name, other settings) is scored again
    earlier = {**DEFAULT_FIT, "max_steps": 2500}
    stale = {"nats": 4.5, "stderr": 0.02, "samples": 50_000, "fit": earlier}
    (tmp_path / "run" / "eval.json").write_text(json.dumps(stale))
    assert report.ensure_evaluated(tmp_path / "run", 50_000, Console(quiet=True))["nats"] == 6.0
    assert len(calls) == 2
