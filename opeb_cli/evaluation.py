"""The independent evaluation protocol: the only source of the nats that opeb reports.

It follows ``../shared/docs/evaluation.md``: draw fresh skills ``z ~ U([-l/2, l/2]^d)``, execute
them greedily in the real environment, split the ``(z, s_n)`` pairs 70/10/20, fit a fresh
diagonal-Gaussian posterior ``q(z | s_n)`` on the 70% (keeping the parameters that score best on
the 10%), and report ``I^V = H(Z) + mean log q(z | s_n)`` on the held-out 20%. Nothing of the
learner's own reward functions is used, so no method grades itself.

The posterior fit itself (network, initial weights, minibatches, step sizes, keep-the-best loop)
is framework-neutral, in :mod:`opeb_cli.posterior_fit`; only its Adam steps run in the backend
named in ``score_samples`` (``backends.<name>.posterior``, imported only then), so importing this
module (and ``opeb --help``) needs neither JAX nor torch, and both backends give the same nats.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from environments import Environment

BATCH = 512
EVAL_EVERY = 200
FIT_STEPS = 8000
QUICK_FIT_STEPS = 2000
QUICK_BATCH = 512
SPLIT = (0.7, 0.1, 0.2)
STREAM_TAG = 0x0E7A1  # keeps the protocol's NumPy streams apart from any training generator


class SkillsetLike(Protocol):
    """What the protocol needs of a skillset: its environment, cube side, skills and actions."""

    env: Environment
    side: float

    def sample_skills(self, rng: np.random.Generator, n: int) -> np.ndarray: ...

    def actions(self, z: np.ndarray) -> np.ndarray: ...


@dataclass
class Samples:
    """Skills executed greedily once each: ``z``, their actions, terminal observations, truth."""

    z: np.ndarray
    a: np.ndarray
    s_n: np.ndarray
    truth: np.ndarray
    l: float  # noqa: E741 (the skill side, named as in the samples file)
    env: str


@dataclass
class EvalResult:
    """``I^V(Z; S_n)`` in nats on the held-out split, with the entropies it is made of.

    ``stderr`` is the standard error of ``nats`` over the held-out samples, ``exp_nats`` the
    effective number of distinguishable skills, ``h_z = d log l`` and ``h_z_given_sn`` the
    estimate ``-mean log q(z | s_n)``. ``samples`` counts all executed skills (all splits).
    ``test_index`` and ``test_log_q`` (per held-out sample) are kept for dumping.
    """

    nats: float
    stderr: float
    exp_nats: float
    h_z: float
    h_z_given_sn: float
    samples: int
    seed: int
    fit_steps: int
    best_step: int
    test_index: np.ndarray | None = field(default=None, repr=False)
    test_log_q: np.ndarray | None = field(default=None, repr=False)

    def summary(self) -> dict[str, float | int]:
        """The scalar fields, ready for JSON."""
        return {k: v for k, v in asdict(self).items() if not isinstance(v, np.ndarray | None)}


def collect_samples(skillset: SkillsetLike, n: int, seed: int) -> Samples:
    """Draw ``n`` fresh skills, execute each greedily once in the real environment."""
    rng = np.random.default_rng([STREAM_TAG, seed, 0])
    return execute_skills(skillset, skillset.sample_skills(rng, n), rng)


def execute_skills(skillset: SkillsetLike, z: np.ndarray, rng: np.random.Generator) -> Samples:
    """Execute skills ``z`` ``[n, d]`` greedily, with environment noise drawn from ``rng``."""
    env = skillset.env
    z = np.asarray(z, dtype=np.float32)
    a = env.validate_actions(skillset.actions(z))
    s_n, truth = env.execute(a, env.sample_noise(rng, len(z)))
    return Samples(
        z=z,
        a=a,
        s_n=np.asarray(s_n, dtype=np.float32),
        truth=np.asarray(truth, dtype=np.float32),
        l=float(skillset.side),
        env=env.name,
    )


def write_samples(path: str | Path, samples: Samples) -> Path:
    """Write ``samples`` as the ``.npz`` of ``evaluation.md`` (readable without unpickling)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as stream:
        np.savez(
            stream,
            z=samples.z,
            a=samples.a,
            s_n=samples.s_n,
            truth=samples.truth,
            l=np.float64(samples.l),
            env=np.array(samples.env),
        )
    return path


def evaluate_skillset(
    skillset: SkillsetLike, samples: int = 50_000, seed: int = 0, backend: str = "jax"
) -> EvalResult:
    """The full protocol: ``samples`` fresh skills, scored with a freshly fitted posterior."""
    data = collect_samples(skillset, samples, seed)
    env = skillset.env
    return score_samples(
        data.z, data.s_n, data.l, env.skill_dim, seed, image_shape=env.image_shape, backend=backend
    )


def quick_evaluate(
    skillset: SkillsetLike, samples: int, seed: int, backend: str = "jax"
) -> EvalResult:
    """The same protocol with a short posterior fit: a cheap point of a training-time curve."""
    data = collect_samples(skillset, samples, seed)
    return score_samples(
        data.z,
        data.s_n,
        data.l,
        skillset.env.skill_dim,
        seed,
        steps=QUICK_FIT_STEPS,
        batch=QUICK_BATCH,
        image_shape=skillset.env.image_shape,
        backend=backend,
    )


def score_samples(
    z: np.ndarray,
    s_n: np.ndarray,
    side: float,
    skill_dim: int,
    seed: int,
    *,
    steps: int = FIT_STEPS,
    batch: int = BATCH,
    eval_every: int = EVAL_EVERY,
    image_shape: tuple[int, int, int] | None = None,
    backend: str = "jax",
) -> EvalResult:
    """``I^V = H(Z) + mean log q(z | s_n)`` on the held-out 20% of ``(z, s_n)``.

    ``side`` is the skill cube's ``l``; the posterior models ``u = z / l``, so
    ``log q(z | s_n) = log q(u | s_n) - d log l``. The split, the initial weights and the
    minibatches all follow from ``seed``, so a seed gives the same nats on the same backend.
    ``backend`` names the framework that fits the posterior (``jax`` or ``torch``).
    ``image_shape`` (rows, cols, channels) marks ``s_n`` as flattened images: the posterior then
    reads them through a convolutional encoder with a spatial soft-argmax.
    """
    z, s_n = _check_inputs(z, s_n, side, skill_dim, image_shape)
    train, valid, test = split_indices(len(z), seed)
    mean, std = standardisation(s_n[train])
    x = (s_n - mean) / std
    u = (z / side).astype(np.float32)
    fitter = _posterior_fitter(backend)
    fitted = fitter.fit_posterior(
        (x[train], u[train]),
        (x[valid], u[valid]),
        seed,
        steps,
        batch,
        eval_every,
        image_shape=image_shape,
    )
    h_z = skill_dim * math.log(side)
    log_q = fitted.log_prob(x[test], u[test]) - h_z
    per_sample = h_z + log_q
    nats = float(np.mean(per_sample))
    return EvalResult(
        nats=nats,
        stderr=float(np.std(per_sample) / math.sqrt(len(test))),
        exp_nats=float(math.exp(nats)),
        h_z=h_z,
        h_z_given_sn=float(-np.mean(log_q)),
        samples=len(z),
        seed=seed,
        fit_steps=steps,
        best_step=fitted.best_step,
        test_index=test,
        test_log_q=log_q,
    )


def _check_inputs(
    z: np.ndarray, s_n: np.ndarray, side: float, skill_dim: int, image_shape: Any
) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z, dtype=np.float32)
    s_n = np.asarray(s_n, dtype=np.float32)
    if z.ndim != 2 or z.shape[1] != skill_dim or s_n.ndim != 2 or len(s_n) != len(z):
        raise ValueError(
            f"need z [N, {skill_dim}] and s_n [N, obs_dim]; got {z.shape} and {s_n.shape}"
        )
    if image_shape is not None and math.prod(image_shape) != s_n.shape[1]:
        raise ValueError(
            f"images of shape {tuple(image_shape)} need {math.prod(image_shape)} values per "
            f"observation; got {s_n.shape[1]}"
        )
    if not side > 0:
        raise ValueError(f"the skill side must be positive, got {side}")
    if len(z) < 20:
        raise ValueError(f"need at least 20 samples to split 70/10/20, got {len(z)}")
    return z, s_n


def split_indices(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A seeded shuffle of ``range(n)`` cut into train (70%), validation (10%) and test (20%)."""
    order = np.random.default_rng([STREAM_TAG, seed, 1]).permutation(n)
    n_train = int(round(SPLIT[0] * n))
    n_valid = int(round(SPLIT[1] * n))
    return order[:n_train], order[n_train : n_train + n_valid], order[n_train + n_valid :]


def standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std of ``x``; a constant feature gets std 1."""
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    return mean.astype(np.float32), np.where(std > 1e-8, std, 1.0).astype(np.float32)


def _posterior_fitter(backend: str) -> Any:
    """The module ``backends.<backend>.posterior``, which offers ``fit_posterior``."""
    from backends import BACKENDS, BackendUnavailableError

    if backend not in BACKENDS:
        raise BackendUnavailableError(
            f"unknown backend {backend!r}; choose one of: {', '.join(BACKENDS)}"
        )
    try:
        return importlib.import_module(f"backends.{backend}.posterior")
    except ModuleNotFoundError as error:
        raise BackendUnavailableError(
            f"evaluating with {backend!r} needs {error.name!r}, which is not installed; "
            f"install it with: pip install -e '.[{backend}]'"
        ) from None
