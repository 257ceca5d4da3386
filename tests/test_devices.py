"""The copies axis over several devices: the split, ``opeb devices``, and one update on four.

``JAX_NUM_CPU_DEVICES`` must be set before JAX starts, so the four-device update runs in a
subprocess: it builds one learner on a one-axis mesh of four simulated CPU devices and one on
the first device alone, takes the same two updates with each, and writes both states. 71
copies do not divide by four, so the padding is exercised too.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from backends.protocol import copy_blocks, padded_copies
from opeb_cli import distributed
from opeb_cli.app import app

REPO = Path(__file__).resolve().parents[1]

TINY_PER_PARAMETER = {
    "estimator": "per-parameter",
    "interaction": {"skills_per_phase": 16, "replay_capacity": 64},
    "policy": {"hidden": [4]},
    "reward": {"inner_steps": 2, "batch": 16, "hidden": [16]},
    "per_parameter": {"inner_steps": 2, "batch": 4},
}

FOUR_DEVICES = textwrap.dedent(
    """
    import json, sys
    import jax
    import numpy as np
    import presets
    from backends.jax import learner as jax_learner
    from opeb_cli.config import Config

    raw = presets.load("smoke")
    raw.update(json.loads(sys.argv[2]))
    config = Config.model_validate(raw)
    states = {}
    for name, devices in (("mesh", jax.devices()), ("one", jax.devices()[:1])):
        learner = jax_learner.Learner(config, devices)
        for _ in range(2):
            metrics = learner.step()
        arrays = learner.arrays()
        metrics.pop("updates_per_second")
        arrays.update({f"metric.{key}": np.float64(value) for key, value in metrics.items()})
        arrays["devices"] = np.asarray(learner.counters["devices"])
        states[name] = arrays
    np.savez(sys.argv[1] + "-mesh.npz", **states["mesh"])
    np.savez(sys.argv[1] + "-one.npz", **states["one"])
    """
)


def four_device_environment() -> dict[str, str]:
    """The subprocess's variables: four simulated CPU devices, and XLA's optimisation off. Both
    states are computed there, under the same flags; the two updates are almost all compile
    time, which this cuts from about 25 s to 10 s an update function."""
    kept = [flag for flag in os.environ.get("XLA_FLAGS", "").split()
            if not flag.startswith("--xla_backend_optimization_level")]  # the suite's level 1
    flags = " ".join([*kept, "--xla_backend_optimization_level=0"])
    return {**os.environ, "JAX_NUM_CPU_DEVICES": "4", "PYTHONPATH": str(REPO), "XLA_FLAGS": flags}


def test_copy_blocks_cover_every_copy_once_in_order() -> None:
    for count in (1, 3, 71, 491):
        for parts in (1, 2, 3, 4, 8):
            blocks = copy_blocks(count, parts)
            assert len(blocks) == parts
            covered = [index for start, stop in blocks for index in range(start, stop)]
            assert covered == list(range(count))
            size = padded_copies(count, parts) // parts
            assert all(stop - start <= size for start, stop in blocks)
            assert padded_copies(count, parts) % parts == 0
            assert 0 <= padded_copies(count, parts) - count < parts


def test_processes_come_from_flags_then_the_backends_variables() -> None:
    jax_env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4",
               "JAX_PROCESS_ID": "2"}
    assert distributed.resolve("jax", environ=jax_env) == distributed.Processes(
        4, 2, "10.0.0.1:1234"
    )
    assert distributed.resolve("jax", process_id=3, environ=jax_env).index == 3
    torchrun = {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500", "WORLD_SIZE": "2",
                "RANK": "1"}
    processes = distributed.resolve("torch", environ=torchrun)
    assert processes == distributed.Processes(2, 1, "127.0.0.1:29500")
    assert not processes.main
    assert distributed.resolve("jax", environ={}) == distributed.Processes()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--num-processes", "2"], "2 processes need --coordinator HOST:PORT"),
        (["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"],
         "--process-id must be in 0..1"),
        (["--num-processes", "0"], "--num-processes must be at least 1"),
        (["--num-processes", "2", "--coordinator", "nohost"], "must be HOST:PORT"),
    ],
)
def test_bad_process_flags_are_one_line_and_write_nothing(
    flags: list[str], message: str, workdir: Path
) -> None:
    result = CliRunner().invoke(app, ["train", "--preset", "smoke", *flags, "--out", "run"])
    assert result.exit_code == 2
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (workdir / "run").exists()


def test_devices_reports_the_split_of_a_per_parameter_preset() -> None:
    pytest.importorskip("jax")
    result = CliRunner().invoke(app, ["devices", "--backend", "jax"])
    assert result.exit_code == 0, result.output
    assert "backend: jax" in result.output
    assert "491 copies (490 policy parameters + the skill side)" in result.output
    pathwise = CliRunner().invoke(app, ["devices", "--preset", "four-rooms"])
    assert "no copies axis" in pathwise.output


def test_devices_reports_torch_ranks_from_world_size(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("torch")
    monkeypatch.setenv("WORLD_SIZE", "3")
    result = CliRunner().invoke(app, ["devices", "--backend", "torch"])
    assert result.exit_code == 0, result.output
    assert "world size (ranks): 3" in result.output
    assert "padded to 492 (1 padding copy," in result.output
    assert "rank 2: copies 328-490 (163 + 1 padding)" in result.output


def test_devices_says_torch_ranks_do_not_split_the_paper_copies(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pytest.importorskip("torch")
    monkeypatch.setenv("WORLD_SIZE", "2")
    result = CliRunner().invoke(
        app, ["devices", "--backend", "torch", "--preset", "four-rooms-paper"]
    )
    assert result.exit_code == 0, result.output
    assert "every rank computes all of them" in result.output
    assert "rank 1: copies" not in result.output


@pytest.mark.slow
@pytest.mark.long
def test_one_update_on_four_devices_equals_the_single_device_update(tmp_path: Path) -> None:
    pytest.importorskip("jax")
    import json

    env = four_device_environment()
    out = str(tmp_path / "state")
    done = subprocess.run(
        [sys.executable, "-c", FOUR_DEVICES, out, json.dumps(TINY_PER_PARAMETER)],
        env=env, capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    mesh, one = np.load(out + "-mesh.npz"), np.load(out + "-one.npz")
    assert str(mesh["devices"]) == "4 x cpu"
    assert str(one["devices"]) == "1 x cpu"
    assert set(mesh.files) == set(one.files)
    assert mesh["state.kappa"].shape == (71, 3)
    assert np.any(mesh["state.kappa"] != 0)
    for name in one.files:
        if name == "devices":
            continue
        if one[name].dtype.kind == "f":
            np.testing.assert_allclose(mesh[name], one[name], rtol=2e-4, atol=2e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(mesh[name], one[name], err_msg=name)
