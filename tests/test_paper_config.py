"""``estimator: paper``: what the config accepts and refuses, its presets, state and resume.

Bad input is one ``error:`` line on stderr, exit code 2, and nothing written: the estimator with a
baseline, or with a setting only another estimator reads; the torch backend accepts it. The
learner's state adds the nested bandits and the persistent copies under pinned names, and a run
restored from its checkpoint arrays continues exactly as the uninterrupted one.
"""

from __future__ import annotations

import numpy as np
import pytest

import presets
from opeb_cli.app import app
from opeb_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint, size_bound
from opeb_cli.config import Config
from opeb_cli.resolve import resolve_config

PAPER = ["train", "--preset", "four-rooms-paper", "--backend", "jax"]
PAPER_PRESETS = [name for name in presets.names() if name.endswith("-paper")]


def assert_one_line_error(result, *expected: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in expected:
        assert text in lines[0], lines[0]
    assert "Traceback" not in result.output


def test_every_task_has_a_paper_preset() -> None:
    assert sorted(PAPER_PRESETS) == [
        "four-rooms-paper",
        "four-rooms-pick-place-paper",
        "qr-nav-paper",
        "qr-pick-place-paper",
    ]
    for name in PAPER_PRESETS:
        config = resolve_config(None, name, None, [], None, "jax")
        assert config.estimator == "paper" and config.env == name.removesuffix("-paper")
    # the default preset of an environment stays its pathwise one
    assert resolve_config("four-rooms", None, None, [], None, None).estimator == "pathwise"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--algo", "eb"], ["estimator paper is OPEB's", "eb"]),
        (["--set", "per_parameter.batch=8"], ["'per_parameter.batch'", "per-parameter estimator"]),
        (["--set", "policy.steps_per_update=2"], ["'policy.steps_per_update'", "pathwise"]),
        (["--set", "policy.batch=64"], ["'policy.batch'", "pathwise estimator"]),
    ],
)
def test_paper_with_what_it_does_not_read_is_one_line_and_writes_nothing(
    runner, workdir, fake_backend, args: list[str], expected: list[str]
) -> None:
    result = runner.invoke(app, [*PAPER, *args])
    assert_one_line_error(result, *expected)
    assert list(workdir.iterdir()) == []
    assert fake_backend.seen == []


def test_paper_is_accepted_on_the_torch_backend() -> None:
    """``--backend torch`` with a paper preset passes the backend check (it trains:
    ``tests/test_paper_torch.py``)."""
    from opeb_cli.algos import check_backend

    config = resolve_config(None, "four-rooms-paper", None, [], None, "torch")
    assert config.backend == "torch" and check_backend(config) is config


def test_the_smoke_preset_with_estimator_paper_names_its_per_parameter_keys(
    runner, workdir, fake_backend
) -> None:
    sets = ["--set", "estimator=paper"]
    result = runner.invoke(app, ["train", "--preset", "smoke", "--backend", "jax", *sets])
    assert_one_line_error(result, "'per_parameter.batch'", "(and 1 more)", "*-paper preset")
    assert list(workdir.iterdir()) == []


def test_a_paper_config_written_in_full_reads_back(runner, tmp_path) -> None:
    # `presets show` and a checkpoint write every key, per_parameter.* included (at defaults)
    config = resolve_config(None, "four-rooms-paper", None, [], None, "jax")
    assert Config.model_validate(config.model_dump(mode="json")) == config
    shown = runner.invoke(app, ["presets", "show", "four-rooms-paper"])
    assert shown.exit_code == 0, shown.output
    (tmp_path / "run.yaml").write_text(shown.stdout)
    assert resolve_config(None, None, tmp_path / "run.yaml", [], None, "jax") == config


# --- the learner's state ------------------------------------------------------------------

jax = pytest.importorskip("jax")

TINY = {
    "env": "four-rooms",
    "estimator": "paper",
    "budget": {"updates": 10},
    "interaction": {"skills_per_phase": 32, "replay_capacity": 256},
    "policy": {"hidden": [2]},
    "reward": {"inner_steps": 2, "batch": 16, "hidden": [8], "kl_critics": 2},
    "paper": {"inner_steps": 2, "batch": 8, "outer_steps": 2, "outer_candidates": 2},
}


def tiny_learner():
    from backends.jax.learner import Learner

    return Learner(Config.model_validate(TINY))


def test_the_paper_state_adds_the_bandits_and_the_persistent_copies() -> None:
    from backends.jax.learner import Learner

    learner = tiny_learner()
    n_theta = learner.n_theta
    arrays = learner.arrays()
    pathwise = Learner(Config.model_validate({**TINY, "estimator": "pathwise"})).arrays()
    extra = set(arrays) - set(pathwise)
    assert {"state.lambda.base", "state.lambda.slope", "state.kappa", "state.nu"} <= extra
    assert arrays["state.kappa"].shape == (n_theta, 4) and arrays["state.nu"].shape == (3,)
    assert "state.policy_opt.adam.mu.base" in extra and "state.policy_opt.adam.mu" in pathwise
    copies = {name for name in extra if name.startswith("state.copies.")}
    for net in ("latent_model", "abstraction", "posterior", "kl_critic"):
        name = f"state.copies.{net}.0.weight"
        assert name in copies and arrays[name].shape == (
            n_theta,
            *arrays[f"reward.{net}.0.weight"].shape,
        )
    assert "state.copies_opt.networks.adam.mu.posterior.1.bias" in extra
    assert "state.copies_opt.kl_critic.adam.nu.0.weight" in extra
    np.testing.assert_array_equal(arrays["policy.theta"], arrays["state.lambda.base"])


@pytest.mark.slow
@pytest.mark.long
def test_a_restored_paper_run_continues_exactly_and_its_checkpoint_is_within_bounds(
    tmp_path,
) -> None:
    first = tiny_learner()
    for _ in range(3):
        first.step()
    meta = {
        "config": first.config.model_dump(mode="json"),
        "backend": "jax",
        "algo": "opeb",
        "estimator": "paper",
        "counters": dict(first.counters),
    }
    path = tmp_path / "run.ckpt"
    save_checkpoint(path, Checkpoint(meta=meta, arrays=first.arrays()))
    assert path.stat().st_size <= size_bound(meta)
    loaded = load_checkpoint(path)
    second = tiny_learner()
    second.restore(loaded.arrays, loaded.counters)
    for _ in range(2):
        expected, got = first.step(), second.step()
        for name in ("reward", "gradient_cosine_vs_copies", "grad_log_side", "skill_side"):
            assert got[name] == expected[name], name
    for name, value in first.arrays().items():
        np.testing.assert_array_equal(second.arrays()[name], value, err_msg=name)


@pytest.mark.slow
@pytest.mark.long
def test_two_updates_on_four_devices_equal_the_single_device_updates(tmp_path) -> None:
    """The copies axis (70 copies, padded to 72) split over four simulated CPU devices gives the
    single-device state, as ``tests/test_devices.py`` checks for ``per-parameter``.

    The copies' networks are held (``copy_lr: 0``) and the inner actor takes SGD steps: Adam's
    first steps move a value by about the step whatever its gradient's size, so the
    summation-order differences of the split turn into visible ones on near-zero gradients
    (measured: with the copies' Adam, 3 of 70 entries of ``policy_opt``'s moments off by up to
    1.1e-4; with the inner actor's Adam, 4 of 70 entries of ``lambda.slope``, whose gradient
    is near zero while ``l`` stays at its start). The critics, both actors and the copies'
    data still go through the sharded update.
    """
    import json
    import subprocess
    import sys

    from test_devices import FOUR_DEVICES, four_device_environment

    tiny = {
        "estimator": "paper",
        "interaction": {"skills_per_phase": 16, "replay_capacity": 64},
        "policy": {"hidden": [4], "optimizer": "sgd"},
        "skill_side": {"learn": True},
        "reward": {"inner_steps": 2, "batch": 16, "hidden": [16]},
        "paper": {
            "inner_steps": 2,
            "batch": 4,
            "outer_steps": 2,
            "outer_candidates": 2,
            "copy_lr": 0.0,
        },
    }
    env = four_device_environment()
    out = str(tmp_path / "state")
    done = subprocess.run(
        [sys.executable, "-c", FOUR_DEVICES, out, json.dumps(tiny)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    mesh, one = np.load(out + "-mesh.npz"), np.load(out + "-one.npz")
    assert (str(mesh["devices"]), str(one["devices"])) == ("4 x cpu", "1 x cpu")
    assert set(mesh.files) == set(one.files)
    assert mesh["state.kappa"].shape == (70, 4) and np.any(mesh["state.kappa"] != 0)
    for name in one.files:
        if name == "devices":
            continue
        # a metric such as the slopes' signal-to-noise (a mean over the std of two steps)
        # magnifies summation-order differences: measured 3.5e-4 relative
        rtol = 2e-3 if name.startswith("metric.") else 2e-4
        if one[name].dtype.kind == "f":
            np.testing.assert_allclose(mesh[name], one[name], rtol=rtol, atol=2e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(mesh[name], one[name], err_msg=name)
