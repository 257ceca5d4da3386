"""One run over two processes on localhost, for each backend: it trains, writes one checkpoint.

JAX: two ``opeb train`` processes meet with ``--coordinator``/``--num-processes``/
``--process-id`` (``jax.distributed.initialize``; gloo collectives on the CPU), one simulated
CPU device each, so the mesh spans both processes. torch: ``torchrun --standalone
--nproc_per_node=2`` (gloo). In both, process 0 alone writes the run folder; ``opeb eval``
reads the checkpoint, which records both processes in its ``devices``, and the run ends in the
arrays of the same run in one process (the processes split the copies, nothing else).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from opeb_cli.app import app
from opeb_cli.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "train", "--preset", "smoke", "--set", "estimator=per-parameter",
    "--set", "policy.hidden=[4]", "--set", "interaction.skills_per_phase=16",
    "--set", "interaction.replay_capacity=64", "--set", "reward.inner_steps=2",
    "--set", "reward.batch=16", "--set", "reward.hidden=[16]",
    "--set", "per_parameter.inner_steps=1", "--set", "per_parameter.batch=4",
    "--set", "budget.updates=4", "--set", "logging.log_every=1",
    "--set", "logging.checkpoint_every=2",
]
OPEB = [sys.executable, "-m", "opeb_cli"]

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def environment(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPEB_TORCH_COMPILE": "0", **extra}
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "WORLD_SIZE",
                 "RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    return env


def check_run(run: Path, backend: str, devices: str) -> dict[str, np.ndarray]:
    """One valid run folder written by process 0 alone, which ``opeb eval`` reads."""
    assert sorted(path.name for path in run.iterdir()) == [
        ".lock", "checkpoints", "config.yaml", "metrics.jsonl", "run.ckpt", "run.json"
    ]
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 4  # one record per update, from process 0 only
    checkpoint = load_checkpoint(run / "run.ckpt")
    assert checkpoint.counters["updates"] == 4
    assert checkpoint.counters["devices"] == devices
    assert checkpoint.meta["backend"] == backend
    result = CliRunner().invoke(app, ["eval", str(run), "--samples", "400", "--json"])
    assert result.exit_code == 0, result.output
    assert '"nats"' in result.output
    return checkpoint.arrays


def train_alone(run: Path, backend: str) -> dict[str, np.ndarray]:
    """The same run in this one process."""
    result = CliRunner().invoke(app, [*TINY, "--backend", backend, "--out", str(run)])
    assert result.exit_code == 0, result.output
    return load_checkpoint(run / "run.ckpt").arrays


def assert_same_arrays(arrays: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> None:
    assert set(arrays) == set(reference)
    for name, value in reference.items():
        if value.dtype.kind == "f":
            np.testing.assert_allclose(arrays[name], value, rtol=2e-4, atol=2e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(arrays[name], value, err_msg=name)


@pytest.mark.long
def test_two_jax_processes_train_one_run(tmp_path: Path, short_fits) -> None:
    pytest.importorskip("jax")
    run = tmp_path / "run"
    flags = ["--backend", "jax", "--coordinator", f"127.0.0.1:{free_port()}",
             "--num-processes", "2", "--out", str(run)]
    env = environment(JAX_NUM_CPU_DEVICES="1")
    processes = [
        subprocess.Popen(
            [*OPEB, *TINY, *flags, "--process-id", str(index)], cwd=tmp_path, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        for index in (1, 0)
    ]
    outputs = [process.communicate(timeout=600)[0] for process in processes]
    assert [process.returncode for process in processes] == [0, 0], outputs
    assert "checkpoint:" in outputs[1] and "checkpoint:" not in outputs[0]
    arrays = check_run(run, "jax", "2 x cpu (2 processes)")
    assert_same_arrays(arrays, train_alone(tmp_path / "alone", "jax"))


def test_two_torchrun_ranks_train_the_run_of_one_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, short_fits
) -> None:
    pytest.importorskip("torch")
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    torchrun = torchrun or shutil.which("torchrun")
    assert torchrun is not None, "torchrun is installed with torch"
    run = tmp_path / "run"
    command = [torchrun, "--standalone", "--nproc_per_node=2", "-m", "opeb_cli", *TINY,
               "--backend", "torch", "--out", str(run)]
    done = subprocess.run(command, cwd=tmp_path, env=environment(), capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert done.stdout.count("checkpoint:") == 1
    arrays = check_run(run, "torch", "2 x cpu (2 processes, 1 thread each)")
    monkeypatch.setenv("OPEB_TORCH_COMPILE", "0")
    assert_same_arrays(arrays, train_alone(tmp_path / "alone", "torch"))
