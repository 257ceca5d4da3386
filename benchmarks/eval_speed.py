"""Time the posterior fits of ``opeb eval`` side by side: the legacy fit against the default.

    python benchmarks/eval_speed.py runs/fr runs/frpp runs/qrnav runs/qrpp
    python benchmarks/eval_speed.py runs/qrnav --samples 50000 --fits legacy default
    python benchmarks/eval_speed.py runs/fr --fits default default:max_steps=4000

For each checkpoint (a ``run.ckpt`` or its run folder) the samples are gathered once (``--samples``
fresh skills, evaluation seed ``--seed``, timed as the rollout), then every fit of ``--fits``
scores the same samples with the same split, one after the other in this process, so they see
the same machine load. A fit is a name of :data:`opeb_cli.posterior_fit.FITS`, optionally with
overrides (``name:key=value,key=value``; tuples as ``16/16/16``), so a longer fit or a larger
network can be read against the default (how ``docs/evaluation.md`` checks convergence).
``truth:FIT`` (e.g. ``truth:default``) fits the flat fit ``FIT`` on the rollouts' ground-truth
positions instead of the observations, with the same split: on an image task, where the image is
drawn from the positions and an independent background, ``I(Z; image) <= I(Z; positions)``, so
this reads how far an image fit is from what the images could carry (a reference, itself a lower
bound; not what ``opeb eval`` reports).

Per checkpoint and fit it prints the nats (with their standard error), the steps taken and the
step kept, and the fit's seconds (the posterior fit and the held-out scoring; the rollout is
shared and printed once); then, for each fit, its nats minus the legacy fit's (else the first
fit's) and the legacy fit's seconds over its own. ``--repeat N`` runs the fits N rounds,
interleaved, and takes each fit's median seconds, so one slow moment of a shared machine does
not decide a ratio. ``--fit-seeds K`` fits each fit K times on the same samples and split from
different initial weights and minibatches and reports their mean and spread: a single fit of an
image task can land a tenth of a nat or more from its mean, so convergence is judged on means
(docs/evaluation.md). ``--json FILE`` also writes the rows.
Not a test: minutes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from opeb_cli import evaluation, posterior_fit  # noqa: E402
from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

TRUTH = "truth:"  # a fit on the ground-truth positions (flat), not on the observations
FIT_SEED_STRIDE = 1000  # fit seed k of evaluation seed s is s + FIT_SEED_STRIDE * k


def parse_fit(text: str, images: bool) -> posterior_fit.FitSettings:
    """``name`` or ``name:key=value,...`` to fit settings (for image observations or not);
    ``truth:FIT`` to the flat settings of ``FIT``."""
    if text.startswith(TRUTH):
        return posterior_fit.get_fit(text[len(TRUTH) :], images=False)
    return posterior_fit.get_fit(text, images)


def bench_checkpoint(
    path: Path,
    fits: list[str],
    samples: int,
    seed: int,
    backend: str | None,
    repeat: int = 1,
    fit_seeds: int = 1,
) -> list[dict[str, Any]]:
    """One checkpoint: the samples once, then every fit on them; a row per fit. With
    ``repeat`` > 1 the fits run that many rounds, interleaved (each round every fit once, in
    order), and a row's seconds are the median over its rounds (a fit is deterministic: the
    rounds repeat its nats and only re-measure its time). With ``fit_seeds`` > 1 each fit runs
    that many times on the same samples and split, its weights and minibatches drawn from fit
    seeds ``seed + FIT_SEED_STRIDE * k`` (k = 0 is the evaluation's own fit); the row's nats are
    their mean, with their standard deviation and each one."""
    checkpoint = load_checkpoint(path)
    skillset = Skillset.from_checkpoint(checkpoint)
    backend = backend or checkpoint.meta.get("backend") or "jax"
    env = skillset.env
    started = time.perf_counter()
    data = evaluation.collect_samples(skillset, samples, seed)
    rollout = time.perf_counter() - started
    print(f"{env.name} ({path}): {samples:,} samples rolled out in {rollout:.1f} s", flush=True)
    chosen = []
    for text in fits:
        try:
            chosen.append((text, parse_fit(text, env.image_shape is not None)))
        except posterior_fit.UnknownFitError as error:  # e.g. an image-only fit, flat samples
            print(f"  {text}: skipped ({error})", flush=True)
    rows: dict[str, dict[str, Any]] = {}
    for round_index in range(repeat):
        for text, settings in chosen:
            on_truth = text.startswith(TRUTH)
            name = TRUTH + settings.name if on_truth else settings.name
            for k in range(fit_seeds):
                started = time.perf_counter()
                result = evaluation.score_samples(
                    data.z, data.truth if on_truth else data.s_n, data.l, env.skill_dim, seed,
                    fit=settings, image_shape=None if on_truth else env.image_shape,
                    backend=backend, fit_seed=seed + FIT_SEED_STRIDE * k,
                )
                seconds = time.perf_counter() - started
                row = rows.setdefault(name, {
                    "env": env.name, "checkpoint": str(path), "fit": name, "backend": backend,
                    "nats": result.nats, "stderr": result.stderr, "fit_steps": result.fit_steps,
                    "best_step": result.best_step, "rounds_seconds": [],
                    "rollout_seconds": rollout, "samples": samples,
                    "updates": checkpoint.counters.get("updates"), "fit_seed_nats": [],
                })
                if round_index == 0:
                    row["fit_seed_nats"].append(result.nats)
                row["rounds_seconds"].append(seconds)
                row["seconds"] = float(statistics.median(row["rounds_seconds"]))
                label = f"{name:<24} r{round_index + 1}" if repeat > 1 else f"{name:<28}"
                if fit_seeds > 1:  # the fit seed, and the round when there are several
                    label = f"{name:<24} f{k}" + (f" r{round_index + 1}" if repeat > 1 else "")
                print(
                    f"  {label} {result.nats:7.3f} ± {result.stderr:.3f} nats  "
                    f"{result.fit_steps:5d} steps (kept {result.best_step:5d})  {seconds:7.1f} s",
                    flush=True,
                )
            if fit_seeds > 1 and round_index == 0:
                spread = row["fit_seed_nats"]
                row["nats"] = float(statistics.mean(spread))
                row["fit_seed_std"] = float(statistics.stdev(spread))
                print(
                    f"  {name:<28} {row['nats']:7.3f} mean over {fit_seeds} fit seeds, std "
                    f"{row['fit_seed_std']:.3f} (lowest {min(spread):.3f})",
                    flush=True,
                )
    return list(rows.values())


def print_summary(rows: list[dict[str, Any]]) -> None:
    """Each fit against its checkpoint's legacy fit (else its first): nats difference and the
    legacy fit's seconds over its own."""
    print("\nenv                    fit                           nats      s   d nats  speed-up")
    base: dict[str, dict[str, Any]] = {}
    for row in rows:
        if row["fit"] == "legacy" or row["checkpoint"] not in base:
            base[row["checkpoint"]] = row
    for row in rows:
        ref = base[row["checkpoint"]]
        extra = "" if ref is row else (
            f"  {row['nats'] - ref['nats']:+6.3f}  {ref['seconds'] / row['seconds']:6.2f}x"
        )
        print(
            f"{row['env']:<22} {row['fit']:<28} {row['nats']:6.3f} {row['seconds']:6.1f}{extra}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--samples", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default=None, help="default: the one that trained")
    parser.add_argument("--fits", nargs="+", default=["legacy", "default"])
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    parser.add_argument(
        "--repeat", type=int, default=1,
        help="rounds of the fits, interleaved; a fit's seconds are its median over them",
    )
    parser.add_argument(
        "--fit-seeds", type=int, default=1,
        help="fits per fit on the same samples and split, from different initial weights and "
        "minibatches; a row's nats are their mean (the fit's own spread)",
    )
    args = parser.parse_args(argv)
    if args.fit_seeds < 1:
        parser.error("--fit-seeds must be at least 1")
    for text in args.fits:  # refuse a fit of neither kind of observation before any rollout
        try:
            parse_fit(text, images=False)
        except posterior_fit.UnknownFitError:
            parse_fit(text, images=True)
    rows = []
    for path in args.checkpoints:
        rows.extend(
            bench_checkpoint(
                path, args.fits, args.samples, args.seed, args.backend, args.repeat,
                args.fit_seeds,
            )
        )
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=2) + "\n", "utf-8")
    print_summary(rows)


if __name__ == "__main__":
    main()
