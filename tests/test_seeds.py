"""``opeb train --seeds`` and ``opeb eval`` on a folder of seeds.

Most tests train with the fake backend in the child processes (``tests/fake_opeb.py``), in
milliseconds; one trains two real seeds of the smoke preset and evaluates them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import TINY_RUN
from test_cli import assert_one_line_error, fake_result

from opeb_cli import evaluation, seeds
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint

FAKE_OPEB = Path(__file__).resolve().parent / "fake_opeb.py"
FAKE_TRAIN = ["train", "--preset", "smoke", "--backend", "jax"]


@pytest.fixture
def fake_children(monkeypatch: pytest.MonkeyPatch, fake_backend) -> None:
    """The seeds' child processes run ``opeb`` with the fake backend (so does this process)."""
    monkeypatch.setattr(seeds, "child_command", lambda: [sys.executable, str(FAKE_OPEB)])


def scripted(nats: list[float]):
    """A fake single-run result whose nats are the next of ``nats``, one per call."""
    remaining = iter(nats)

    def score(skillset, samples, seed, backend):
        result = fake_result(samples)
        result.nats = next(remaining)
        return result

    return score


def whole(score):
    """A fake of ``evaluation.evaluate`` (result and samples) from one of the result alone."""
    return lambda skillset, samples, seed, backend, *rest: (
        score(skillset, samples, seed, backend), None
    )


def updates_of(folder: Path) -> int:
    return int(load_checkpoint(folder).counters["updates"])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("0-9", list(range(10))),
        ("0,3,7", [0, 3, 7]),
        ("0-2,5", [0, 1, 2, 5]),
        (" 4 , 1-2 ", [4, 1, 2]),
        ("7", [7]),
        ("3-3", [3]),
    ],
)
def test_seed_lists_parse(text: str, expected: list[int]) -> None:
    assert seeds.parse_seeds(text) == expected


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--seeds", ""], ["an item is empty"]),
        (["--seeds", "0,,2"], ["an item is empty"]),
        (["--seeds", "5-2"], ["'5-2' is reversed"]),
        (["--seeds", "-1"], ["'-1' is negative"]),
        (["--seeds", "-3-2"], ["is negative"]),
        (["--seeds", "a"], ["'a' is not a whole number"]),
        (["--seeds", "1.5"], ["'1.5' is not a whole number"]),
        (["--seeds", "0-2,2"], ["seed 2 is given twice"]),
        (["--seeds", "0-4294967296"], ["above the largest seed"]),
        (["--seeds", "0-1", "--seed", "3"], ["--seeds and --seed"]),
        (["--seeds", "0-1", "--resume", "run"], ["drop --seeds"]),
        (["--seeds", "0-1", "--num-processes", "2"], ["drop --coordinator, --num-processes"]),
        (["--seeds", "0-1", "--coordinator", "h:1"], ["drop --coordinator"]),
        (["--seeds", "0-1", "--set", "estimator=magic"], ["'estimator'"]),
    ],
)
def test_bad_seeds_input_is_one_line_and_writes_nothing(
    runner, workdir, fake_children, args: list[str], expected: list[str]
) -> None:
    result = runner.invoke(app, [*FAKE_TRAIN, *args, "--out", "run"])
    assert_one_line_error(result, *expected)
    assert list(workdir.iterdir()) == []


def test_seeds_refused_under_a_launcher_of_several_processes(
    runner, workdir, fake_children, monkeypatch
) -> None:
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    result = runner.invoke(app, [*FAKE_TRAIN, "--seeds", "0-1", "--out", "run"])
    assert_one_line_error(result, "unset JAX_NUM_PROCESSES")
    assert list(workdir.iterdir()) == []


def test_seeds_train_each_into_its_own_run_folder(runner, workdir, fake_children) -> None:
    result = runner.invoke(
        app, [*FAKE_TRAIN, "--seeds", "0,2-3", "--set", "budget.updates=5", "--out", "run"]
    )
    assert result.exit_code == 0, result.output
    run = workdir / "run"
    assert json.loads((run / "seeds.json").read_text())["seeds"] == [0, 2, 3]
    assert sorted(path.name for path in run.iterdir()) == [
        ".lock", "config.yaml", "logs", "seed-0", "seed-2", "seed-3", "seeds.json",
    ]  # fmt: skip
    for seed in (0, 2, 3):
        folder = run / f"seed-{seed}"
        checkpoint = load_checkpoint(folder)
        assert checkpoint.config["seed"] == seed and checkpoint.counters["updates"] == 5
        assert yaml.safe_load((folder / "config.yaml").read_text())["seed"] == seed
        assert f"seed {seed}: done at update 5/5; checkpoint {Path('run') / f'seed-{seed}'}" in (
            result.stdout
        )
        assert "checkpoint:" in (run / "logs" / f"seed-{seed}.log").read_text()
    assert seeds.is_multi_seed(run) and not seeds.is_multi_seed(run / "seed-0")
    # every seed shares the config, its seed aside
    shared = yaml.safe_load((run / "config.yaml").read_text())
    own = yaml.safe_load((run / "seed-3" / "config.yaml").read_text())
    assert {**own, "seed": shared["seed"]} == shared


def test_resume_of_a_multi_seed_folder_leaves_complete_seeds_and_finishes_the_rest(
    runner, workdir, fake_children
) -> None:
    args = [*FAKE_TRAIN, "--seeds", "0-2", "--set", "budget.updates=4", "--out", "run",
            "--set", "logging.log_every=1"]  # fmt: skip
    assert runner.invoke(app, args).exit_code == 0
    run = workdir / "run"
    # seed 0 extended on its own; seed 1 as if killed before its first checkpoint; seed 2 as if
    # never started (Ctrl-C while it waited)
    alone = runner.invoke(app, ["train", "--resume", "run/seed-0", "--set", "budget.updates=6"])
    assert alone.exit_code == 0, alone.output
    seed_0 = (run / "seed-0" / "run.ckpt").read_bytes()
    (run / "seed-1" / "run.ckpt").unlink()
    for path in (run / "seed-2").iterdir():
        path.unlink()
    (run / "seed-2").rmdir()
    result = runner.invoke(app, ["train", "--resume", "run", "--set", "budget.updates=6"])
    assert result.exit_code == 0, result.output
    assert "seeds already complete, left as they are: 0" in result.stdout
    assert (run / "seed-0" / "run.ckpt").read_bytes() == seed_0
    for seed in (1, 2):
        assert updates_of(run / f"seed-{seed}") == 6
        assert load_checkpoint(run / f"seed-{seed}").config["seed"] == seed
        lines = (run / f"seed-{seed}" / "metrics.jsonl").read_text().splitlines()
        assert [json.loads(line)["updates"] for line in lines] == list(range(1, 7))
    assert yaml.safe_load((run / "config.yaml").read_text())["budget"]["updates"] == 6
    again = runner.invoke(app, ["train", "--resume", "run"])
    assert_one_line_error(again, "already has its whole budget")


def test_a_failing_seed_does_not_stop_the_others_and_exits_1(
    runner, workdir, fake_children, monkeypatch
) -> None:
    monkeypatch.setenv("OPEB_TEST_FAILING_SEED", "1")
    args = [*FAKE_TRAIN, "--seeds", "0-2", "--set", "budget.updates=5", "--out", "run"]
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert lines == [
        f"error: training stopped: seed(s) 1 of run failed (see {Path('run/logs')}); continue "
        "with: opeb train --resume run"
    ]
    assert "seed 1 failed (exit 1)" in result.stdout and "not finite" in result.stdout
    assert [updates_of(workdir / f"run/seed-{seed}") for seed in (0, 2)] == [5, 5]
    assert not (workdir / "run/seed-1/run.ckpt").exists()


def test_resume_of_a_multi_seed_folder_refuses_what_does_not_fit(
    runner, workdir, fake_children
) -> None:
    train = [*FAKE_TRAIN, "--seeds", "0-1", "--set", "budget.updates=2", "--out", "run"]
    assert runner.invoke(app, train).exit_code == 0
    (workdir / "run" / "seed-1" / "run.ckpt").unlink()  # one seed left to resume
    before = sorted((path, path.stat().st_mtime_ns) for path in (workdir / "run").rglob("*"))
    for args, expected in [
        (["--seed", "1"], "drop --seed"),
        (["--seeds", "0-1"], "drop --seeds"),
        (["--preset", "smoke"], "drop --preset"),
        (["--out", "elsewhere"], "drop --out"),
        (["--set", "policy.lr=0.5"], "cannot change 'policy.lr'"),
        (["--algo", "vic"], "--algo vic"),
        (["--env", "qr-nav"], "--env qr-nav"),
        (["--process-id", "0"], "drop --coordinator"),
    ]:
        result = runner.invoke(app, ["train", "--resume", "run", *args])
        assert_one_line_error(result, expected)
    after = sorted((path, path.stat().st_mtime_ns) for path in (workdir / "run").rglob("*"))
    assert after == before
    assert not (workdir / "elsewhere").exists()


@pytest.mark.slow
def test_ctrl_c_stops_every_seed_with_its_checkpoint_and_exits_130(runner, tmp_path) -> None:
    env = {**os.environ, "OPEB_TEST_STEP_SECONDS": "0.05"}
    args = [*FAKE_TRAIN, "--seeds", "0-2", "--set", "budget.updates=400",
            "--set", "logging.log_every=1", "--out", "run"]  # fmt: skip
    process = subprocess.Popen(
        [sys.executable, str(FAKE_OPEB), *args], cwd=tmp_path, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    run = tmp_path / "run"
    deadline = time.monotonic() + 120
    while not all((run / f"seed-{s}" / "metrics.jsonl").exists() for s in (0, 1)):
        assert process.poll() is None and time.monotonic() < deadline, process.stdout.read()
        time.sleep(0.05)
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output
    assert "continue with: opeb train --resume run" in output
    # two seeds train at a time here (or one, on a single core): seed 2 never started
    started = [seed for seed in range(3) if (run / f"seed-{seed}").exists()]
    assert started == list(range(seeds.parallel_jobs(3)))
    for seed in started:
        done = updates_of(run / f"seed-{seed}")
        assert 0 < done < 400, output
        assert f"seed {seed}: interrupted at update {done}/400" in output
    env["OPEB_TEST_STEP_SECONDS"] = "0"
    resumed = subprocess.run(
        [sys.executable, str(FAKE_OPEB), "train", "--resume", "run"], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert [updates_of(run / f"seed-{seed}") for seed in range(3)] == [400] * 3


def fake_seeds(run: Path, make_checkpoint, numbers: list[int]) -> None:
    for number in numbers:
        path = make_checkpoint(f"{run.name}/seed-{number}")
        assert path.parent.parent == run
    (run / "seeds.json").write_text(json.dumps({"format": "opeb-seeds", "version": 1,
                                                "seeds": numbers}))  # fmt: skip


def test_eval_of_a_seed_folder_scores_every_seed_and_gives_the_statistics(
    runner, make_checkpoint, monkeypatch, tmp_path
) -> None:
    run = tmp_path / "many"
    fake_seeds(run, make_checkpoint, [0, 1, 2, 10])
    scores = [5.0, 6.0, 7.5, 4.0, 5.0, 6.0, 7.5, 4.0]  # the seeds in order, twice
    monkeypatch.setattr(evaluation, "evaluate", whole(scripted(scores)))
    result = runner.invoke(app, ["eval", str(run), "--samples", "100", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report == json.loads((run / "eval.json").read_text())
    assert report["training_seeds"] == [0, 1, 2, 10]
    assert report["nats"] == [5.0, 6.0, 7.5, 4.0]
    summary = report["statistics"]
    assert summary["mean"] == pytest.approx(5.625)
    assert summary["std"] == pytest.approx(np.std([5.0, 6.0, 7.5, 4.0], ddof=1))
    assert (summary["worst"], summary["worst_seed"]) == (4.0, 10)
    assert summary["iqm"] == pytest.approx(5.5)  # the middle two: 5 and 6
    assert summary["ci_mean"][0] < 5.625 < summary["ci_mean"][1]
    for row in report["seeds"]:
        own = json.loads((run / f"seed-{row['training_seed']}" / "eval.json").read_text())
        assert own["nats"] == row["nats"] and own["samples"] == 100
    table = runner.invoke(app, ["eval", str(run), "--samples", "100"], env={"COLUMNS": "200"})
    assert table.exit_code == 0, table.output
    for text in ("5.625 ± 1.493", "4.000 (seed 10)", "IQM", "95% CI of the mean"):
        assert text in table.stdout


def test_eval_of_a_seed_folder_refuses_dump_and_notes_untrained_seeds(
    runner, make_checkpoint, monkeypatch, tmp_path
) -> None:
    run = tmp_path / "many"
    fake_seeds(run, make_checkpoint, [0])
    manifest = {"format": "opeb-seeds", "version": 1, "seeds": [0, 1]}
    (run / "seeds.json").write_text(json.dumps(manifest))
    monkeypatch.setattr(evaluation, "evaluate", whole(lambda s, n, seed, backend: fake_result(n)))
    dumped = runner.invoke(app, ["eval", str(run), "--dump", str(tmp_path / "x.npz")])
    assert_one_line_error(dumped, "--dump writes one run's samples")
    result = runner.invoke(app, ["eval", str(run), "--samples", "100", "--json"])
    assert result.exit_code == 0, result.output
    assert "seed(s) 1 of" in result.stderr and "not evaluated" in result.stderr
    assert json.loads(result.stdout)["statistics"]["std"] is None  # one seed: no spread


@pytest.mark.slow
def test_two_real_smoke_seeds_train_in_their_own_processes(runner, workdir) -> None:
    # Real training in the children (what each seed's evaluation does is the single-run
    # command's, tested in test_cli; the seed folder's evaluation is tested above).
    pytest.importorskip("jax")
    result = runner.invoke(app, [*TINY_RUN, "--seeds", "0-1", "--out", "run"])
    assert result.exit_code == 0, result.output
    records = [
        [json.loads(line) for line in (workdir / f"run/seed-{s}/metrics.jsonl").open()]
        for s in (0, 1)
    ]
    assert [row["updates"] for row in records[0]] == list(range(2, 25, 2))
    assert [row["updates"] for row in records[1]] == list(range(2, 25, 2))
    assert [row["reward"] for row in records[0]] != [row["reward"] for row in records[1]]
    for seed in (0, 1):
        checkpoint = load_checkpoint(workdir / f"run/seed-{seed}")
        assert checkpoint.config["seed"] == seed and checkpoint.counters["updates"] == 24


def test_eval_of_a_seed_folder_leaves_non_finite_nats_out_of_the_statistics(
    runner, make_checkpoint, monkeypatch, tmp_path
) -> None:
    run = tmp_path / "many"
    fake_seeds(run, make_checkpoint, [0, 1, 2])
    monkeypatch.setattr(evaluation, "evaluate", whole(scripted([float("nan"), 3.0, 4.0])))
    result = runner.invoke(app, ["eval", str(run), "--samples", "100", "--json"])
    assert result.exit_code == 0, result.output
    assert "seed(s) 0 scored no finite nats" in result.stderr
    report = json.loads(result.stdout)
    assert report["nats"] == [None, 3.0, 4.0]
    assert (report["statistics"]["seeds"], report["statistics"]["mean"]) == (2, 3.5)
    assert report["statistics"]["worst_seed"] == 1
