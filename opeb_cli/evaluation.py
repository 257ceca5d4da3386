"""The independent evaluation protocol: the only source of the nats that opeb reports.

It follows ``../shared/docs/evaluation.md``: draw fresh skills ``z ~ U([-l/2, l/2]^d)``, execute
them greedily in the real environment, split the ``(z, s_n)`` pairs 70/10/20, fit a fresh
diagonal-Gaussian posterior ``q(z | s_n)`` on the 70% (keeping the parameters that score best on
the 10%), and report ``I^V = H(Z) + mean log q(z | s_n)`` on the held-out 20%. Nothing of the
learner's own reward functions is used, so no method grades itself.

The posterior fit itself (its settings, network, initial weights, minibatches, step sizes,
keep-the-best loop and early stop) is framework-neutral, in :mod:`opeb_cli.posterior_fit`; only
its optimiser steps run in the backend named in ``score_samples`` (``backends.<name>.posterior``,
imported only then), so importing this module (and ``opeb --help``) needs neither JAX nor torch,
and both backends give the same nats. Rollouts and scoring go in chunks, so the memory an
evaluation takes grows with the samples it keeps, not with the trajectories (:mod:`eval_limits`
bounds the count before anything runs).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from environments import Environment
from opeb_cli import blend_maps, posterior_fit
from opeb_cli.posterior_fit import FitSettings

ROLLOUT_CHUNK = 4096  # skills executed at once: bounds the rollout's memory, fixes the streams
# held-out samples scored at once: posterior_fit.ENCODE_CHUNK, so that scoring an image posterior
# reuses the encoder compiled for its validation
SCORE_CHUNK = posterior_fit.ENCODE_CHUNK
CUBE_SLACK = 1e-5  # how far past the skill cube's faces a float32 skill may round
EXP_LIMIT = 709.0  # the largest nats whose exp is a finite float
SPLIT = (0.7, 0.1, 0.2)
MIN_SAMPLES = 20  # the fewest the 70/10/20 split takes (14 / 2 / 4)
STREAM_TAG = 0x0E7A1  # keeps the protocol's NumPy streams apart from any training generator


class SkillsetLike(Protocol):
    """What the protocol needs of a skillset: its environment, cube side, skills and actions."""

    env: Environment
    side: float

    def sample_skills(self, rng: np.random.Generator, n: int) -> np.ndarray: ...

    def actions(self, z: np.ndarray) -> np.ndarray: ...


class Progress(Protocol):
    """Told how far each phase is: ``rollout`` (skills executed), ``fit`` (steps taken, of the
    most the fit takes; ``detail`` the best validation score so far) and ``score``."""

    def __call__(self, phase: str, done: int, total: int, detail: str = "") -> None: ...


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
    ``fit_steps`` is the number of steps the fit took, ``best_step`` the one whose parameters it
    kept, ``fit`` its settings (:class:`opeb_cli.posterior_fit.FitSettings`).
    ``nats_per_coordinate`` splits ``nats`` by skill coordinate: the posterior is diagonal, so
    ``nats`` is the sum over coordinates ``i`` of ``H(Z_i) + mean log q(z_i | s_n)``, and a
    coordinate near 0 is one the final states say nothing of. ``test_index`` and ``test_log_q``
    (per held-out sample) are kept for dumping. ``blend_colours``: the pure colours whose blend
    maps an image fit read (:mod:`opeb_cli.blend_maps`; empty when none). ``uniform_weight``:
    the weight of the uniform density mixed into each coordinate's posterior, chosen on the
    validation split (the fit's ``uniform_mix``; 0: the posterior as fitted).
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
    fit: dict[str, Any] = field(default_factory=dict)
    nats_per_coordinate: list[float] = field(default_factory=list)
    test_index: np.ndarray | None = field(default=None, repr=False)
    test_log_q: np.ndarray | None = field(default=None, repr=False)
    blend_colours: list[list[float]] = field(default_factory=list)
    uniform_weight: float = 0.0

    def summary(self) -> dict[str, Any]:
        """The plain fields (numbers, the fit's settings), ready for JSON."""
        return {k: v for k, v in asdict(self).items() if not isinstance(v, np.ndarray | None)}


def collect_samples(
    skillset: SkillsetLike, n: int, seed: int, progress: Progress | None = None
) -> Samples:
    """Draw ``n`` fresh skills, execute each greedily once in the real environment.

    The skills are drawn at once; they are executed ``ROLLOUT_CHUNK`` at a time (each chunk's
    environment noise drawn in turn from the same generator) into arrays allocated once, so the
    rollouts' trajectories never exist for more than one chunk.
    """
    rng = np.random.default_rng([STREAM_TAG, seed, 0])
    env = skillset.env
    z = np.asarray(skillset.sample_skills(rng, n), dtype=np.float32)
    a = np.empty((n, env.action_dim), np.float32)
    s_n = np.empty((n, env.obs_dim), np.float32)
    truth = np.empty((n, env.truth_dim), np.float32)
    for start in range(0, n, ROLLOUT_CHUNK):
        part = execute_skills(skillset, z[start : start + ROLLOUT_CHUNK], rng)
        stop = start + len(part.z)
        a[start:stop], s_n[start:stop], truth[start:stop] = part.a, part.s_n, part.truth
        if progress is not None:
            progress("rollout", stop, n)
    return Samples(z=z, a=a, s_n=s_n, truth=truth, l=float(skillset.side), env=env.name)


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


def evaluate(
    skillset: SkillsetLike,
    samples: int = 50_000,
    seed: int = 0,
    backend: str = "jax",
    fit: str | FitSettings = "default",
    progress: Progress | None = None,
) -> tuple[EvalResult, Samples]:
    """The full protocol: ``samples`` fresh skills, scored with a freshly fitted posterior;
    returns the result and the samples it scored (gathered once)."""
    data = collect_samples(skillset, samples, seed, progress)
    env = skillset.env
    result = score_samples(
        data.z,
        data.s_n,
        data.l,
        env.skill_dim,
        seed,
        fit=fit,
        image_shape=env.image_shape,
        backend=backend,
        progress=progress,
    )
    return result, data


def evaluate_skillset(
    skillset: SkillsetLike,
    samples: int = 50_000,
    seed: int = 0,
    backend: str = "jax",
    fit: str | FitSettings = "default",
) -> EvalResult:
    """The full protocol's result alone (:func:`evaluate`)."""
    return evaluate(skillset, samples, seed, backend, fit)[0]


def quick_evaluate(
    skillset: SkillsetLike,
    samples: int,
    seed: int,
    backend: str = "jax",
    fit: str | FitSettings = "default",
) -> EvalResult:
    """The same protocol and (by default) the same fit on fewer samples: a point of a
    training-time curve, comparable with the final ``opeb eval`` of the same checkpoint."""
    return evaluate_skillset(skillset, samples, seed, backend, fit)


def score_samples(
    z: np.ndarray,
    s_n: np.ndarray,
    side: float,
    skill_dim: int,
    seed: int,
    *,
    fit: str | FitSettings = "default",
    steps: int | None = None,
    batch: int | None = None,
    eval_every: int | None = None,
    image_shape: tuple[int, int, int] | None = None,
    backend: str = "jax",
    progress: Progress | None = None,
    fit_seed: int | None = None,
) -> EvalResult:
    """``I^V = H(Z) + mean log q(z | s_n)`` on the held-out 20% of ``(z, s_n)``.

    ``side`` is the skill cube's ``l``; the posterior models ``u = z / l``, so
    ``log q(z | s_n) = log q(u | s_n) - d log l``. The split, the initial weights and the
    minibatches all follow from ``seed``, so a seed gives the same nats on the same backend;
    ``fit_seed``, when given, draws the initial weights and minibatches instead (the same split),
    which measures the fit's own spread.
    ``backend`` names the framework that fits the posterior (``jax`` or ``torch``), ``fit`` the
    fit's settings (a name of :data:`opeb_cli.posterior_fit.FITS`, or settings); ``steps``
    (the most steps, and the schedule's length; an image fit's head phase takes at most as many),
    ``batch`` and ``eval_every`` override them.
    ``image_shape`` (rows, cols, channels) marks ``s_n`` as flattened images: the posterior then
    reads them through the fit's convolutional encoder.
    """
    settings = _settings(fit, steps, batch, eval_every, image_shape is not None)
    z, s_n = _check_inputs(z, s_n, side, skill_dim, image_shape)
    train, valid, test = split_indices(len(z), seed)
    colours: list[list[float]] = []  # the pure colours whose blend maps the fit reads
    if image_shape is not None and settings.blend_maps:
        s_n, image_shape, colours = blend_maps.with_blend_maps(
            s_n, image_shape, settings.blend_maps, train, _maps_progress(progress)
        )
    maps = len(colours)  # channels after each pixel's own, read as they are (in [0, 1])
    if maps and settings.blend_moments:  # each map's mass and centroid, after the image
        s_n = np.concatenate([s_n, blend_maps.map_moments(s_n, image_shape, maps)], axis=1)
    mean, std = input_standardisation(s_n[train], image_shape, maps)
    u = (z / side).astype(np.float32)
    fitter = _posterior_fitter(backend)

    def standardised(rows: np.ndarray) -> np.ndarray:
        return (s_n[rows] - mean) / std

    def fit_progress(done: int, total: int, best: float) -> None:
        # the fit's last call comes after it, with done == total, also when it stopped early
        if progress is not None and done < total:
            progress("fit", done, total, f"best validation log q {best:.3f}")

    fitted = fitter.fit_posterior(
        (standardised(train), u[train]),
        (standardised(valid), u[valid]),
        seed if fit_seed is None else fit_seed,
        settings,
        image_shape=image_shape,
        progress=fit_progress,
    )
    if progress is not None:
        detail = f"kept step {fitted.best_step:,} (validation log q {fitted.best_score:.3f})"
        progress("fit", fitted.steps, fitted.steps, detail)
    weight = 0.0
    if settings.uniform_mix > 0.0:  # the uniform mixture's weight, chosen on validation
        valid_terms = np.concatenate([
            fitted.log_prob_terms(standardised(rows), u[rows]) for rows in _chunks(valid)
        ])
        weight = posterior_fit.choose_uniform_weight(valid_terms, settings.uniform_mix)
    h_z = skill_dim * math.log(side)
    log_q = np.empty(len(test), np.float64)
    # log q(u | s_n) is the sum of its coordinates' terms log q(u_i | s_n) = log q(z_i | s_n)
    # + log l: one pass gives both the nats and each coordinate's share of them
    coordinate_sums = np.zeros(skill_dim, np.float64)
    done = 0
    for rows in _chunks(test):
        terms = fitted.log_prob_terms(standardised(rows), u[rows])
        terms = posterior_fit.mix_uniform(terms, weight)
        log_q[done : done + len(rows)] = terms.sum(axis=1) - h_z
        coordinate_sums += terms.sum(axis=0)
        done += len(rows)
        if progress is not None:
            progress("score", done, len(test))
    per_sample = h_z + log_q
    nats = float(np.mean(per_sample))
    return EvalResult(
        nats=nats,
        stderr=float(np.std(per_sample) / math.sqrt(len(test))),
        # a near-deterministic skillset's nats can pass what exp holds in a float
        exp_nats=math.exp(nats) if nats < EXP_LIMIT else math.inf,
        h_z=h_z,
        h_z_given_sn=float(-np.mean(log_q)),
        samples=len(z),
        seed=seed,
        fit_steps=fitted.steps,
        best_step=fitted.best_step,
        fit=settings.summary(),
        nats_per_coordinate=[float(v) for v in coordinate_sums / len(test)],
        test_index=test,
        test_log_q=log_q,
        blend_colours=colours,
        uniform_weight=weight,
    )


def _chunks(rows: np.ndarray) -> list[np.ndarray]:
    """``rows`` in runs of :data:`SCORE_CHUNK`, the posterior's log-density's one array shape."""
    return [rows[start : start + SCORE_CHUNK] for start in range(0, len(rows), SCORE_CHUNK)]


def _maps_progress(progress: Progress | None) -> Callable[[int, int], None] | None:
    """The blend maps' progress as the phase ``maps`` of ``progress``."""
    if progress is None:
        return None
    return lambda done, total: progress("maps", done, total)


def _settings(
    fit: str | FitSettings,
    steps: int | None,
    batch: int | None,
    eval_every: int | None,
    images: bool,
) -> FitSettings:
    """The named settings with the given overrides (``steps`` also caps ``min_steps``)."""
    settings = posterior_fit.get_fit(fit, images)
    changes: dict[str, Any] = {}
    if steps is not None:
        changes.update(max_steps=steps, min_steps=min(settings.min_steps, steps))
        if settings.head_steps:  # an image fit's head phase is capped the same way
            changes["head_steps"] = min(settings.head_steps, steps)
    if batch is not None:
        changes["batch"] = batch
    if eval_every is not None:
        changes["eval_every"] = eval_every
    return settings.replace(**changes) if changes else settings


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
    # the posterior's truncated head is a density on the skill cube: a skill outside it would
    # be scored by a density that does not hold there
    reach = float(np.max(np.abs(z))) if z.size else 0.0
    if reach > side / 2 * (1 + CUBE_SLACK):
        raise ValueError(
            f"skills must lie in the cube of side {side} (|z| <= {side / 2}); "
            f"one has |z| = {reach:.4g}"
        )
    if len(z) < MIN_SAMPLES:
        raise ValueError(
            f"need at least {MIN_SAMPLES} samples to split 70/10/20, got {len(z)}"
        )
    return z, s_n


def split_indices(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A seeded shuffle of ``range(n)`` cut into train (70%), validation (10%) and test (20%)."""
    order = np.random.default_rng([STREAM_TAG, seed, 1]).permutation(n)
    n_train = int(round(SPLIT[0] * n))
    n_valid = int(round(SPLIT[1] * n))
    return order[:n_train], order[n_train : n_train + n_valid], order[n_train + n_valid :]


def input_standardisation(
    x: np.ndarray, image_shape: tuple[int, int, int] | None, maps: int
) -> tuple[np.ndarray, np.ndarray]:
    """The mean and std that standardise the posterior's input, from the training rows ``x``:
    :func:`standardisation`, but for images with ``maps`` blend maps (the last channels of
    every pixel), which are read as they are (in [0, 1]), and their moments (the columns after
    the image, masses first: :func:`opeb_cli.blend_maps.map_moments`), whose masses' std is
    floored at a tenth of their mean: a sprite's mass is the same on nearly every image, and
    the rare image where a blend misreads a pixel would otherwise stand hundreds of stds out
    (measured on qr-nav: the fit read 2 nats lower)."""
    mean, std = standardisation(x)
    if image_shape is None or not maps:
        return mean, std
    pixels = math.prod(image_shape)
    column = np.arange(x.shape[1])
    mapped = (column < pixels) & (column % image_shape[2] >= image_shape[2] - maps)
    mean, std = np.where(mapped, 0.0, mean), np.where(mapped, 1.0, std)
    masses = slice(pixels, pixels + maps)
    std[masses] = np.maximum(std[masses], 0.1 * np.abs(mean[masses]))
    return mean.astype(np.float32), std.astype(np.float32)


def standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std of ``x``; a constant feature gets std 1."""
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    return mean.astype(np.float32), np.where(std > 1e-8, std, 1.0).astype(np.float32)


def check_backend(backend: str) -> None:
    """Raise ``BackendUnavailableError`` now, before any rollout, if ``backend`` cannot fit."""
    _posterior_fitter(backend)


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
