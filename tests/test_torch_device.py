"""The torch learner's device: every tensor it makes is placed explicitly, draws stay on the CPU.

No GPU is needed. A learner told to run on the CPU is trained inside ``torch.device("meta")``,
which makes every tensor created without an explicit device a meta tensor (no data): one such
tensor in the learner would either raise when mixed with the learner's CPU tensors or silently
give garbage values. So the run must match, bit for bit, the same run outside the context; on a
GPU the same code path puts those tensors on the GPU. Also: how ``OPEB_TORCH_DEVICE`` is read.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from backends.torch import learner as torch_learner  # noqa: E402
from backends.torch import runtime  # noqa: E402
from tests.test_torch_learner import tiny_config  # noqa: E402


def _steps(learner, steps: int) -> list[dict]:
    rows = [learner.step() for _ in range(steps)]
    for row in rows:
        row.pop("updates_per_second")
    return rows


@pytest.mark.parametrize(
    ("env_name", "estimator"),
    [("four-rooms-pick-place", "pathwise"), ("qr-nav", "per-parameter")],
)
def test_a_learner_makes_no_tensor_on_the_default_device(
    env_name: str, estimator: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(runtime.COMPILE_VARIABLE, "0")
    config = tiny_config(env_name, estimator)
    reference = torch_learner.Learner(config, device="cpu")
    expected_rows = _steps(reference, 2)
    saved, counters = reference.arrays(), dict(reference.counters)
    expected_next = _steps(reference, 1)
    with torch.device("meta"):
        learner = torch_learner.Learner(config, device="cpu")
        rows = _steps(learner, 2)
        arrays = learner.arrays()
        resumed = torch_learner.Learner(config, device="cpu")
        resumed.restore(saved, counters)
        next_rows = _steps(resumed, 1)
    assert rows == expected_rows
    assert next_rows == expected_next
    assert set(arrays) == set(saved)
    for name, value in saved.items():
        np.testing.assert_array_equal(arrays[name], value, err_msg=name)
    for name, value in reference.arrays().items():
        np.testing.assert_array_equal(resumed.arrays()[name], value, err_msg=name)


def test_the_device_variable_is_read_and_checked() -> None:
    assert runtime.training_device({runtime.DEVICE_VARIABLE: "cpu"}) == torch.device("cpu")
    if not torch.cuda.is_available():
        assert runtime.training_device({}) == torch.device("cpu")
        with pytest.raises(runtime.DeviceError, match="no CUDA device"):
            runtime.training_device({runtime.DEVICE_VARIABLE: "cuda"})
    with pytest.raises(runtime.DeviceError, match="runs on cpu or cuda"):
        runtime.training_device({runtime.DEVICE_VARIABLE: "meta"})
    with pytest.raises(runtime.DeviceError, match="not a torch device"):
        runtime.training_device({runtime.DEVICE_VARIABLE: "gpu0"})


def test_the_devices_counter_names_the_device() -> None:
    assert runtime.describe_devices(1, torch.device("cpu")).startswith("1 x cpu (")
    assert runtime.describe_devices(2).startswith("2 x cpu (2 processes")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_train_refuses_a_missing_device_before_writing(
    runner, workdir, monkeypatch: pytest.MonkeyPatch
) -> None:
    from opeb_cli.app import app

    monkeypatch.setenv(runtime.DEVICE_VARIABLE, "cuda")
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--backend", "torch", "--out", "run"]
    )
    assert result.exit_code == 2, result.output
    assert "OPEB_TORCH_DEVICE='cuda', but torch sees no CUDA device" in result.output
    assert not (workdir / "run").exists()
