"""``opeb eval RUN`` on a folder of seeds (``opeb train --seeds``): every seed, then statistics.

Each ``RUN/seed-N`` that holds a ``run.ckpt`` is evaluated exactly as ``opeb eval RUN/seed-N
--json`` would (the same command, called here once per seed; it writes ``RUN/seed-N/eval.json``),
with the same ``--samples``, evaluation ``--seed`` and ``--backend``. Then the per-seed nats and
the statistics over training seeds (:mod:`opeb_cli.stats`: mean ± sample std, the worst seed, the
IQM and 95% stratified-bootstrap intervals of the mean and the IQM) are printed, and all of it is
written to ``RUN/eval.json``; ``--json`` prints that object. The ``±`` beside a single seed's nats
is the evaluator's standard error over its held-out samples, not a spread over seeds.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from opeb_cli import stats
from opeb_cli.checkpoint import CheckpointError
from opeb_cli.seeds import MANIFEST, read_manifest, trained_seeds


def evaluate_seeds(
    run: Path,
    *,
    samples: int,
    seed: int,
    as_json: bool,
    dump: Path | None,
    backend: str | None,
    fit: str = "default",
) -> dict[str, Any]:
    """Evaluate every trained seed of ``run``; print and write the per-seed and overall results."""
    from opeb_cli.app import evaluate

    if dump is not None:
        raise CheckpointError(
            f"--dump writes one run's samples; {str(run)!r} holds several seeds: pass "
            f"{str(run / 'seed-N')!r}"
        )
    found = trained_seeds(run)
    if (run / MANIFEST).is_file():
        missing = sorted(set(read_manifest(run)) - {number for number, _ in found})
        if missing:
            listing = ", ".join(map(str, missing))
            typer.echo(f"note: seed(s) {listing} of {run} have no run.ckpt yet; not evaluated",
                       err=True)  # fmt: skip
    if not found:
        raise CheckpointError(f"{str(run)!r} holds no trained seed (no seed-N/run.ckpt)")
    per_seed = []
    for number, folder in found:
        if not as_json:
            typer.echo(f"evaluating seed {number} ({folder})", err=True)
        captured = io.StringIO()
        with contextlib.redirect_stdout(captured):
            evaluate(checkpoint=folder, samples=samples, seed=seed, as_json=True, dump=None,
                     backend=backend, fit=fit)  # fmt: skip
        per_seed.append({"training_seed": number, "run_dir": str(folder),
                         **json.loads(captured.getvalue())})  # fmt: skip
    nats = [row["nats"] for row in per_seed]  # None where the evaluation was not finite
    scored = [row for row in per_seed if isinstance(row["nats"], int | float)]
    if len(scored) < len(per_seed):
        left_out = ", ".join(str(row["training_seed"]) for row in per_seed if row not in scored)
        typer.echo(f"note: seed(s) {left_out} scored no finite nats; left out of the statistics",
                   err=True)  # fmt: skip
    if not scored:
        raise CheckpointError(f"no seed of {str(run)!r} scored finite nats")
    summary = stats.summarize([[float(row["nats"]) for row in scored]])
    summary["worst_seed"] = min(scored, key=lambda row: row["nats"])["training_seed"]
    report = {
        "run": str(run),
        "training_seeds": [row["training_seed"] for row in per_seed],
        "nats": nats,
        "statistics": summary,
        "samples": samples,
        "eval_seed": seed,
        "seeds": per_seed,
    }
    try:
        (run / "eval.json").write_text(json.dumps(report, indent=2) + "\n", "utf-8")
    except OSError as error:
        typer.echo(f"note: eval.json not written ({error.strerror})", err=True)
    if as_json:
        typer.echo(json.dumps(report))
        return report
    console = Console()
    table = Table("training seed", "I^V (nats)", "± (evaluator's stderr)", "samples",
                  title=f"I^V(Z; S_n) of each seed of {run}")  # fmt: skip
    for row in per_seed:
        table.add_row(str(row["training_seed"]), _number(row["nats"]), _number(row["stderr"]),
                      f"{row['samples']:,}")  # fmt: skip
    console.print(table)
    overall = Table(title="over training seeds", show_header=False)
    for name, value in stats.describe(summary):
        if name.startswith("worst"):
            value += f" (seed {summary['worst_seed']})"
        overall.add_row(name, value)
    console.print(overall)
    return report


def _number(value: Any) -> str:
    return f"{value:.3f}" if isinstance(value, int | float) else "not finite"
