"""A real training stopped by Ctrl-C (SIGINT), SIGTERM or killed outright (SIGKILL), then resumed.

The subprocess runs ``opeb train`` through a small wrapper that makes every update last at least
20 ms, so the signal lands mid-run on any machine. After SIGKILL at a random point, the resumed run
must end with a valid checkpoint, and ``metrics.jsonl`` must hold no update twice and no gap
wider than the checkpoint interval.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY_RUN

from opeb_cli import history
from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint

pytest.importorskip("jax")

REPO = Path(__file__).resolve().parents[1]
SLOWED = (
    "import sys, time\n"
    "from opeb_cli import training\n"
    "should_stop = training.RunHooks.should_stop\n"
    "def slowed(self):\n"
    "    time.sleep(0.02)\n"
    "    return should_stop(self)\n"
    "training.RunHooks.should_stop = slowed\n"
    "from opeb_cli.app import main\n"
    "sys.argv = ['opeb', *sys.argv[1:]]\n"
    "main()\n"
)
EVERY_UPDATE = ["--set", "logging.log_every=1"]


def start(cwd: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", SLOWED, *TINY_RUN, *EVERY_UPDATE, *args, "--out", "run"],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def wait_for_update(process: subprocess.Popen, run: Path, update: int) -> None:
    """Block until ``metrics.jsonl`` records ``update``; fail if the process ends first."""
    deadline = time.monotonic() + 240
    metrics = run / "metrics.jsonl"
    while time.monotonic() < deadline:
        if metrics.exists():
            complete = metrics.read_text().split("\n")[:-1]
            if complete and json.loads(complete[-1])["updates"] >= update:
                return
        if process.poll() is not None:
            pytest.fail(f"training ended before update {update}:\n{process.stdout.read()}")
        time.sleep(0.002)
    process.kill()
    pytest.fail(f"no update {update} within 240 s")


def recorded(run: Path) -> list[int]:
    return [json.loads(line)["updates"] for line in (run / "metrics.jsonl").open()]


@pytest.mark.slow
def test_ctrl_c_writes_a_checkpoint_says_where_and_exits_130(runner, tmp_path: Path) -> None:
    process = start(tmp_path)
    wait_for_update(process, tmp_path / "run", 4)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 130, output
    run = Path("run")
    assert f"checkpoint: {run / 'run.ckpt'}" in output
    assert f"continue with: opeb train --resume {run}" in output
    done = load_checkpoint(tmp_path / "run").counters["updates"]
    assert 4 <= done < 24
    assert recorded(tmp_path / "run") == list(range(1, done + 1))
    resumed = runner.invoke(app, ["train", "--resume", str(tmp_path / "run")])
    assert resumed.exit_code == 0, resumed.output
    assert recorded(tmp_path / "run") == list(range(1, 25))


@pytest.mark.slow
def test_sigterm_checkpoints_at_the_update_reached_exits_143_and_resumes(
    runner, tmp_path: Path
) -> None:
    process = start(tmp_path)
    wait_for_update(process, tmp_path / "run", 5)
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 143, output
    assert "SIGTERM: stopping after this update" in output
    assert f"continue with: opeb train --resume {Path('run')}" in output
    done = load_checkpoint(tmp_path / "run").counters["updates"]
    assert 5 <= done < 24
    # The checkpoint is at the last update recorded: nothing trained after it was lost.
    assert recorded(tmp_path / "run") == list(range(1, done + 1))
    resumed = runner.invoke(app, ["train", "--resume", str(tmp_path / "run")])
    assert resumed.exit_code == 0, resumed.output
    assert recorded(tmp_path / "run") == list(range(1, 25))
    assert load_checkpoint(tmp_path / "run").counters["updates"] == 24


@pytest.mark.slow
@pytest.mark.long
def test_sigkill_at_a_random_point_then_resume_loses_at_most_one_interval(
    runner, tmp_path: Path, tiny_run: Path
) -> None:
    seed = int.from_bytes(os.urandom(4), "little")
    rng = random.Random(seed)
    every = 4
    process = start(tmp_path, "--set", f"logging.checkpoint_every={every}")
    run = tmp_path / "run"
    wait_for_update(process, run, rng.randint(every + 1, 20))
    time.sleep(rng.uniform(0.0, 0.03))  # anywhere in an update: computing, recording, writing
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL, f"seed {seed}"
    killed_at = load_checkpoint(run).counters["updates"]  # intact despite the kill
    resumed = runner.invoke(app, ["train", "--resume", str(run)])
    assert resumed.exit_code == 0, f"seed {seed}: {resumed.output}"
    final = load_checkpoint(run)
    assert final.counters["updates"] == 24, f"seed {seed}"
    updates = recorded(run)
    assert len(updates) == len(set(updates)), f"seed {seed}: an update recorded twice"
    assert updates == sorted(updates) and updates[-1] == 24, f"seed {seed}"
    assert max(b - a for a, b in zip([0, *updates], updates)) <= every, f"seed {seed}"
    for count, path in history.kept(run):
        assert load_checkpoint(path).counters["updates"] == count
    assert not list(run.rglob(".tmp-*")), f"seed {seed}"
    # The killed-and-resumed run is the uninterrupted one (logging does not change training).
    straight = {row["updates"]: row for row in map(json.loads, (tiny_run / "metrics.jsonl").open())}
    timeless = {"train_seconds", "updates_per_second"}
    for line in (run / "metrics.jsonl").open():
        row = json.loads(line)
        if row["updates"] in straight:
            expected = {k: v for k, v in straight[row["updates"]].items() if k not in timeless}
            assert {k: v for k, v in row.items() if k not in timeless} == expected, (
                f"seed {seed}, killed after the checkpoint of update {killed_at}"
            )
