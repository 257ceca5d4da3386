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

Per checkpoint and fit it prints the nats (with their standard error), the steps taken and the
step kept, and the fit's seconds (the posterior fit and the held-out scoring; the rollout is
shared and printed once); then, for each fit, its nats minus the legacy fit's (else the first
fit's) and the legacy fit's seconds over its own. ``--json FILE`` also writes the rows.
Not a test: minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from opeb_cli import evaluation, posterior_fit  # noqa: E402
from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402


def parse_fit(text: str, images: bool) -> posterior_fit.FitSettings:
    """``name`` or ``name:key=value,...`` to fit settings (for image observations or not)."""
    return posterior_fit.get_fit(text, images)


def bench_checkpoint(
    path: Path, fits: list[str], samples: int, seed: int, backend: str | None
) -> list[dict[str, Any]]:
    """One checkpoint: the samples once, then every fit on them; a row per fit."""
    checkpoint = load_checkpoint(path)
    skillset = Skillset.from_checkpoint(checkpoint)
    backend = backend or checkpoint.meta.get("backend") or "jax"
    env = skillset.env
    started = time.perf_counter()
    data = evaluation.collect_samples(skillset, samples, seed)
    rollout = time.perf_counter() - started
    print(f"{env.name} ({path}): {samples:,} samples rolled out in {rollout:.1f} s", flush=True)
    rows = []
    for text in fits:
        settings = parse_fit(text, env.image_shape is not None)
        started = time.perf_counter()
        result = evaluation.score_samples(
            data.z, data.s_n, data.l, env.skill_dim, seed,
            fit=settings, image_shape=env.image_shape, backend=backend,
        )
        seconds = time.perf_counter() - started
        row = {
            "env": env.name, "checkpoint": str(path), "fit": settings.name, "backend": backend,
            "nats": result.nats, "stderr": result.stderr, "fit_steps": result.fit_steps,
            "best_step": result.best_step, "seconds": seconds, "rollout_seconds": rollout,
            "samples": samples, "updates": checkpoint.counters.get("updates"),
        }
        rows.append(row)
        print(
            f"  {settings.name:<28} {result.nats:7.3f} ± {result.stderr:.3f} nats  "
            f"{result.fit_steps:5d} steps (kept {result.best_step:5d})  {seconds:7.1f} s",
            flush=True,
        )
    return rows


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
    args = parser.parse_args(argv)
    for text in args.fits:
        parse_fit(text, images=False)  # refuse a bad fit before any rollout
    rows = []
    for path in args.checkpoints:
        rows.extend(bench_checkpoint(path, args.fits, args.samples, args.seed, args.backend))
        if args.json is not None:
            args.json.write_text(json.dumps(rows, indent=2) + "\n", "utf-8")
    print_summary(rows)


if __name__ == "__main__":
    main()
