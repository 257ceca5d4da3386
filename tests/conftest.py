"""Shared fixtures: a CLI runner, an isolated working folder, synthetic checkpoints, a fake backend.

The fake backend stands in for a real learner: it follows the hooks protocol (records metrics,
writes checkpoints, honours ``should_stop``) with arrays in the checkpoint layout, in milliseconds.

Real trainings share one persistent JAX compilation cache for the session (inherited by the
training subprocesses some tests start), small computations included, so each distinct jitted
function compiles once; it is set in ``pytest_configure``, before any test module imports JAX.
XLA compiles at optimisation level 1 without its expensive LLVM passes (:data:`FAST_COMPILE`,
inherited too): most real tests are compile time (the per-parameter update compiles in 9 to 11 s
instead of 22 to 26), and measured, the suite took 698 s instead of 874. Results move by rounding
only (the paper gradient test's mean cosine 0.334 against 0.375; the torch and JAX fits agree);
level 0 compiles no faster than level 1 and moved the torch-JAX fit comparison by 0.25 nats.
Torch steps run eagerly (``OPEB_TORCH_COMPILE=0``, inherited the same way): inductor's compile of a
step costs tens of seconds on a cold cache, several minutes while the other worker holds the other
core, and computes what the eager step does (``test_torch_learner.py`` checks that, when asked).
"""

from __future__ import annotations

import atexit
import functools
import importlib.util
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

import backends
import environments
from backends import core
from environments import get_environment
from opeb_cli import evaluation
from opeb_cli.checkpoint import Checkpoint, save_checkpoint
from opeb_cli.config import Config, policy_sizes
from opeb_cli.skillset import mlp_to_arrays

# XLA's CPU compiler at optimisation level 1 without its expensive LLVM passes (see the docstring).
FAST_COMPILE = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"


def pytest_configure(config: pytest.Config) -> None:
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        folder = tempfile.mkdtemp(prefix="opeb-test-jax-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        atexit.register(shutil.rmtree, folder, True)
    os.environ.setdefault("OPEB_TORCH_COMPILE", "0")
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE}".strip()


@pytest.fixture(autouse=True)
def nothing_allowed_to_import() -> Any:
    """Each test starts as a fresh ``opeb`` process would: no environment import path allowed
    (the CLI allows its --env, and everything with --trust-env) and none built yet."""
    environments.forget_allowed_code()
    yield
    environments.forget_allowed_code()
    environments._build.cache_clear()


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture
def short_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every posterior fit of the protocol takes 200 steps (the protocol is otherwise as is).

    For the tests that check what ``opeb eval`` reads and writes, not how many nats it finds:
    the full 8,000-step fit takes about 25 s of two CPU cores even on a few hundred samples.
    """
    monkeypatch.setattr(
        evaluation, "score_samples", functools.partial(evaluation.score_samples, steps=200)
    )


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty current folder whose ``runs`` subfolder is the default runs folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("OPEB_RUNS_DIR", raising=False)
    return tmp_path


def load_script(relative: str) -> Any:
    """The module of a script outside the packages (``diagnostics/NAME.py``), loaded by path."""
    path = Path(__file__).resolve().parents[1] / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def skillset_arrays(config: Config, seed: int = 0) -> dict[str, np.ndarray]:
    """Random arrays in the checkpoint layout of :mod:`opeb_cli.skillset` for ``config``."""
    env = get_environment(config.env)
    rng = np.random.default_rng(seed)
    sizes = policy_sizes(config, env.obs_dim, env.skill_dim, env.action_dim)
    arrays = {
        "policy.theta": rng.normal(0, 0.5, core.count_parameters(sizes)).astype(np.float32),
        "skill_side.log_side": np.asarray(np.log(config.skill_side.initial), dtype=np.float32),
        "reward.obs_mean": np.zeros(env.obs_dim, np.float32),
        "reward.obs_std": np.ones(env.obs_dim, np.float32),
    }
    latent = config.reward.latent_dim
    inputs = {"latent_model": env.action_dim, "abstraction": env.obs_dim, "posterior": latent}
    outputs = {"latent_model": latent, "abstraction": latent, "posterior": env.skill_dim}
    for name, n_in in inputs.items():
        widths = [n_in, *config.reward.hidden, 2 * outputs[name]]
        layers = [
            (rng.normal(0, 0.3, (a, b)).astype(np.float32), np.zeros(b, np.float32))
            for a, b in zip(widths[:-1], widths[1:])
        ]
        arrays.update(mlp_to_arrays(layers, f"reward.{name}"))
    return arrays


@pytest.fixture
def make_checkpoint(tmp_path: Path) -> Callable[..., Path]:
    """Write a valid synthetic checkpoint (smoke-sized config) and return its path."""

    def make(folder: str = "trained", **counters: Any) -> Path:
        config = Config.model_validate({"policy": {"hidden": [16]}, "reward": {"hidden": [16]}})
        meta = {
            "config": config.model_dump(mode="json"),
            "env": config.env,
            "backend": "jax",
            "algo": config.algo,
            "estimator": config.estimator,
            "counters": {"updates": 3, "skills_executed": 192, "primitive_steps": 960,
                         "train_seconds": 1.5, **counters},
        }
        path = tmp_path / folder / "run.ckpt"
        return save_checkpoint(path, Checkpoint(meta, skillset_arrays(config)))

    return make


class FakeBackend:
    """A learner that trains nothing: it reports through the hooks as a real one does."""

    name = "jax"

    def __init__(self) -> None:
        self.seen: list[Config] = []
        self.arrays: dict[str, np.ndarray] = {}
        self.step: Callable[[Any, int], None] = lambda hooks, update: None

    def check(self) -> None:
        """Nothing to check."""

    def train(self, config: Config, hooks: Any, resume: Any = None) -> dict[str, Any]:
        self.seen.append(config)
        counters = {"updates": 0, "skills_executed": 0, "primitive_steps": 0, "train_seconds": 0.0}
        self.arrays = arrays = skillset_arrays(config)
        if resume is not None:
            counters.update(resume.counters)
            self.arrays = arrays = dict(resume.arrays)
        while counters["updates"] < config.budget.updates:
            counters["updates"] += 1
            counters["skills_executed"] += config.interaction.skills_per_phase
            counters["primitive_steps"] += 5 * config.interaction.skills_per_phase
            self.step(hooks, counters["updates"])
            if counters["updates"] % config.logging.log_every == 0:
                hooks.record({**counters, "reward": 1.0 / counters["updates"],
                              "kl_replay": float("nan"), "skill_side": np.float32(1.0)})
            if counters["updates"] % config.logging.checkpoint_every == 0:
                hooks.checkpoint(arrays, dict(counters))
            if hooks.should_stop():
                break
        hooks.checkpoint(arrays, dict(counters))
        return counters


@pytest.fixture
def fake_backend(monkeypatch: pytest.MonkeyPatch) -> FakeBackend:
    """``backends.get_backend('jax')`` returns a :class:`FakeBackend`; other names as before."""
    fake = FakeBackend()
    real = backends.get_backend
    monkeypatch.setattr(backends, "get_backend", lambda name: fake if name == "jax" else real(name))
    return fake


# A tiny real run of the smoke preset: 24 updates, a record every 2, a checkpoint every 8. The
# resume, determinism and interruption tests all use this config, so its jitted update compiles
# once per session (logging.* is not part of the compiled computation).
TINY_RUN = [
    "train",
    "--preset",
    "smoke",
    "--backend",
    "jax",
    "--set",
    "budget.updates=24",
    "--set",
    "logging.log_every=2",
    "--set",
    "logging.checkpoint_every=8",
]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of one uninterrupted real :data:`TINY_RUN` (trained once per session)."""
    pytest.importorskip("jax")
    from opeb_cli.app import app

    run = tmp_path_factory.mktemp("tiny") / "run"
    result = CliRunner().invoke(app, [*TINY_RUN, "--out", str(run)])
    assert result.exit_code == 0, result.output
    return run
