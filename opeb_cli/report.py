"""``opeb report``: seeds x algorithms x environments, trained or gathered, in the paper's Table 1.

Each run lives in ``<out>/runs/<env>/<algo>/seed-<N>``. A folder that already holds a
``run.ckpt`` is gathered as it is (delete it to train it again); otherwise it is trained with the
environment's preset, ``--algo``, ``--seed``, the report's budget for that algorithm
(:data:`REPORT_UPDATES`, ``--updates ALGO=N``) and the user's ``--set`` values. A run without an
``eval.json`` of at least ``--samples`` skills is then scored by the evaluation protocol
(:mod:`opeb_cli.evaluation`, evaluation seed 0). Run folders from elsewhere join with ``--from``.

Outputs in ``<out>``: ``table.md`` (mean and standard deviation of nats over seeds, with the skills
executed and primitive steps beside each entry, and the interactions each algorithm needed to
reach the highest level every seed of both reached), ``results.json`` (every run's numbers) and
``nats-vs-interactions.png`` (quick-evaluation nats during training and the final evaluation,
against skills executed on a log scale, mean and standard deviation over seeds per algorithm).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config
from opeb_cli.resolve import ConfigError

ALGO_ORDER = ("opeb", "eb", "vic", "gcrl")
ALGO_TITLES = {"opeb": "OPEB", "eb": "EB", "vic": "VIC", "gcrl": "GCRL"}
# The report's default budgets: small enough for the 3-seed four-rooms report to finish on two
# loaded CPU cores (README, "Baselines and the Table-1 report"); --updates ALGO=N changes them.
REPORT_UPDATES = {"opeb": 500, "eb": 150, "vic": 500, "gcrl": 500}
QUICK_EVALS_PER_RUN = 4
QUICK_EVAL_SAMPLES = 5000


@dataclass
class RunResult:
    """One run's final evaluation, interactions, and its quick-evaluation curve."""

    env: str
    algo: str
    seed: int
    run_dir: str
    nats: float
    stderr: float
    samples: int
    updates: int
    skills_executed: int
    primitive_steps: int
    train_seconds: float
    curve: list[tuple[int, float]] = field(default_factory=list)  # (skills executed, quick nats)


def parse_updates(items: Iterable[str]) -> dict[str, int]:
    """``["eb=100", ...]`` over the default budgets; one :class:`ConfigError` line otherwise."""
    budgets = dict(REPORT_UPDATES)
    for item in items:
        algo, equals, text = item.partition("=")
        if not equals or algo not in REPORT_UPDATES or not text.isdigit() or int(text) < 1:
            raise ConfigError(
                f"--updates {item!r}: expected ALGO=N with ALGO one of "
                f"{', '.join(ALGO_ORDER)} and N a positive whole number"
            )
        budgets[algo] = int(text)
    return budgets


def run_dir_of(out: Path, env: str, algo: str, seed: int) -> Path:
    return out / "runs" / env / algo / f"seed-{seed}"


def report_sets(algo: str, updates: int) -> list[str]:
    """The budget and logging a report run gets before the user's ``--set`` values."""
    every = max(1, updates // QUICK_EVALS_PER_RUN)
    return [
        f"budget.updates={updates}",
        f"logging.quick_eval_every={every}",
        f"logging.quick_eval_samples={QUICK_EVAL_SAMPLES}",
        f"logging.checkpoint_every={every}",
        f"logging.log_every={max(1, min(every, 50))}",
    ]


def plan_configs(
    envs: list[str],
    algos: list[str],
    seeds: list[int],
    updates: dict[str, int],
    sets: list[str],
) -> list[Config]:
    """Every run's resolved config, checked before anything is trained."""
    from opeb_cli.algos import check_backend
    from opeb_cli.resolve import resolve_config

    unknown = [algo for algo in algos if algo not in ALGO_ORDER]
    if unknown:
        raise ConfigError(f"unknown algo {unknown[0]!r}; choose from: {', '.join(ALGO_ORDER)}")
    configs = []
    for env in envs:
        for algo in algos:
            for seed in seeds:
                layer = [*report_sets(algo, updates[algo]), *sets]
                config = resolve_config(env, None, None, layer, seed, "jax", algo)
                configs.append(check_backend(config))
    return configs


def ensure_trained(config: Config, run_dir: Path, console: Console) -> None:
    """Train ``config`` into ``run_dir`` unless it already holds a checkpoint."""
    if (run_dir / "run.ckpt").exists():
        console.print(f"gathering {run_dir}", markup=False, highlight=False)
        return
    import backends
    from opeb_cli.training import run_training

    run_training(config, backends.get_backend(config.backend), run_dir, console)


def ensure_evaluated(run_dir: Path, samples: int, console: Console) -> dict[str, Any]:
    """The run's ``eval.json`` (written by the protocol here when missing or smaller)."""
    path = run_dir / "eval.json"
    if path.exists():
        found = json.loads(path.read_text("utf-8"))
        if int(found.get("samples", 0)) >= samples:
            return found
    from opeb_cli import evaluation
    from opeb_cli.skillset import Skillset
    from opeb_cli.training import jsonable

    checkpoint = load_checkpoint(run_dir)
    skillset = Skillset.from_checkpoint(checkpoint)
    console.print(f"evaluating {run_dir} ({samples:,} skills)", markup=False, highlight=False)
    result = evaluation.evaluate_skillset(skillset, samples, 0, backend="jax")
    counters = checkpoint.counters
    found = jsonable(
        {
            **result.summary(),
            "skills_executed": counters.get("skills_executed"),
            "primitive_steps": counters.get("primitive_steps"),
            "train_seconds": counters.get("train_seconds"),
            "backend": checkpoint.meta.get("backend"),
            "algo": checkpoint.meta.get("algo", "opeb"),
            "eval_backend": "jax",
            "env": skillset.env.name,
            "checkpoint": str(run_dir / "run.ckpt"),
        }
    )
    path.write_text(json.dumps(found, indent=2) + "\n", "utf-8")
    return found


def read_curve(run_dir: Path) -> list[tuple[int, float]]:
    """``(skills executed, quick nats)`` of every record of ``metrics.jsonl`` that has them."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    curve = []
    for line in path.read_text("utf-8").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row.get("quick_nats"), int | float) and row.get("skills_executed"):
            curve.append((int(row["skills_executed"]), float(row["quick_nats"])))
    return curve


def load_result(run_dir: Path, samples: int, console: Console) -> RunResult:
    """A finished run folder's result (evaluated here if it has no ``eval.json`` yet)."""
    evaluation = ensure_evaluated(run_dir, samples, console)
    checkpoint = load_checkpoint(run_dir)
    config = checkpoint.config
    counters = checkpoint.counters
    return RunResult(
        env=str(checkpoint.meta.get("env", config.get("env"))),
        algo=str(checkpoint.meta.get("algo", "opeb")),
        seed=int(config.get("seed", 0)),
        run_dir=str(run_dir),
        nats=float(evaluation["nats"]),
        stderr=float(evaluation["stderr"]),
        samples=int(evaluation["samples"]),
        updates=int(counters.get("updates", 0)),
        skills_executed=int(counters.get("skills_executed", 0)),
        primitive_steps=int(counters.get("primitive_steps", 0)),
        train_seconds=float(counters.get("train_seconds", 0.0)),
        curve=read_curve(run_dir),
    )


def group(results: list[RunResult]) -> dict[tuple[str, str], list[RunResult]]:
    """Results by ``(env, algo)``, each list sorted by seed."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for result in results:
        groups.setdefault((result.env, result.algo), []).append(result)
    return {key: sorted(runs, key=lambda r: r.seed) for key, runs in groups.items()}


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and (population, as over the paper's seeds) standard deviation."""
    array = np.asarray(values, dtype=float)
    return float(array.mean()), float(array.std())


def skills_to_reach(runs: list[RunResult], level: float) -> float | None:
    """Mean over seeds of the skills executed when a run's nats first reached ``level``.

    The run's quick-evaluation curve and its final evaluation count; None when a seed never
    reached it.
    """
    reached = []
    for run in runs:
        points = sorted([*run.curve, (run.skills_executed, run.nats)])
        hit = next((skills for skills, nats in points if nats >= level), None)
        if hit is None:
            return None
        reached.append(hit)
    return float(np.mean(reached))


def best_nats(run: RunResult) -> float:
    """The highest nats a run showed: its quick evaluations and its final evaluation."""
    return max([run.nats, *(nats for _, nats in run.curve)])


def _count(value: float) -> str:
    for size, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if value >= size:
            return f"{value / size:.3g}{suffix}"
    return f"{value:.0f}"


def table_markdown(results: list[RunResult]) -> str:
    """The paper's Table 1 over ``results``, interactions beside each entry, and the ratios."""
    groups = group(results)
    envs = list(dict.fromkeys(result.env for result in results))
    algos = [algo for algo in ALGO_ORDER if any(key[1] == algo for key in groups)]
    header = "| task | " + " | ".join(ALGO_TITLES[algo] for algo in algos) + " |"
    lines = [header, "| --- |" + " --- |" * len(algos)]
    for env in envs:
        cells = []
        for algo in algos:
            runs = groups.get((env, algo))
            if not runs:
                cells.append("")
                continue
            mean, std = mean_std([run.nats for run in runs])
            skills = np.mean([run.skills_executed for run in runs])
            steps = np.mean([run.primitive_steps for run in runs])
            cells.append(
                f"{mean:.2f} ± {std:.2f} ({_count(skills)} skills, {_count(steps)} steps, "
                f"{len(runs)} seeds)"
            )
        lines.append(f"| `{env}` | " + " | ".join(cells) + " |")
    lines += ["", *_ratio_lines(groups, envs)]
    lines += [
        "",
        "Nats: `opeb eval`'s protocol (evaluation seed 0) on each seed's final skillset, mean ± "
        "standard deviation over seeds; skills and primitive steps: the environment interactions "
        "of training, mean over seeds.",
    ]
    return "\n".join(lines).rstrip() + "\n"


def _ratio_lines(groups: dict[tuple[str, str], list[RunResult]], envs: list[str]) -> list[str]:
    lines = []
    for env in envs:
        opeb = groups.get((env, "opeb"))
        if not opeb:
            continue
        opeb_skills = float(np.mean([run.skills_executed for run in opeb]))
        for algo in ALGO_ORDER[1:]:
            other = groups.get((env, algo))
            if not other:
                continue
            other_skills = float(np.mean([run.skills_executed for run in other]))
            level = min(best_nats(run) for run in [*opeb, *other])
            mine, theirs = skills_to_reach(opeb, level), skills_to_reach(other, level)
            text = (
                f"- `{env}`, {ALGO_TITLES[algo]} / OPEB skills executed in training: "
                f"{_count(other_skills)} / {_count(opeb_skills)} = {other_skills / opeb_skills:.3g}"
            )
            if mine is not None and theirs is not None:
                text += (
                    f"; to first reach {level:.2f} nats (reached by every seed of both): "
                    f"{_count(theirs)} / {_count(mine)} = {theirs / mine:.3g}"
                )
            lines.append(text + ".")
    return lines


def draw_curves(results: list[RunResult], out_path: Path) -> Path:
    """Nats against skills executed (log scale), one colour per algorithm, a panel per task."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    groups = group(results)
    envs = list(dict.fromkeys(result.env for result in results))
    figure = Figure(figsize=(6.5 * len(envs), 4.8), layout="constrained")
    FigureCanvasAgg(figure)
    axes = np.atleast_1d(figure.subplots(1, len(envs)))
    colours = {"opeb": "tab:blue", "eb": "tab:red", "vic": "tab:green", "gcrl": "tab:orange"}
    for ax, env in zip(axes, envs):
        for algo in ALGO_ORDER:
            runs = groups.get((env, algo))
            if not runs:
                continue
            colour = colours[algo]
            length = min(len(run.curve) for run in runs)
            if length:
                skills = np.mean([[p[0] for p in run.curve[:length]] for run in runs], axis=0)
                nats = np.asarray([[p[1] for p in run.curve[:length]] for run in runs])
                ax.plot(skills, nats.mean(axis=0), color=colour, marker=".", label=None)
                ax.fill_between(
                    skills,
                    nats.mean(0) - nats.std(0),
                    nats.mean(0) + nats.std(0),
                    color=colour,
                    alpha=0.2,
                    lw=0,
                )
            mean, std = mean_std([run.nats for run in runs])
            ax.errorbar(
                np.mean([run.skills_executed for run in runs]),
                mean,
                yerr=std,
                color=colour,
                marker="*",
                markersize=12,
                capsize=4,
                ls="none",
                label=f"{ALGO_TITLES[algo]} (final: {mean:.2f} ± {std:.2f})",
            )
        ax.set_xscale("log")
        ax.set_xlabel("environment interactions (skills executed)")
        ax.set_ylabel("I^V(Z; S_n) (nats)")
        ax.set_title(f"{env}: nats vs interactions")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=9)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_path, dpi=110)
    return out_path


def find_runs(folder: Path) -> list[Path]:
    """Every run folder (one holding a ``run.ckpt``) under ``folder``, sorted."""
    return sorted(path.parent for path in folder.glob("**/run.ckpt"))


def write_report(results: list[RunResult], out: Path) -> tuple[Path, Path, Path]:
    """``table.md``, ``results.json`` and ``nats-vs-interactions.png`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    table = out / "table.md"
    table.write_text(table_markdown(results), "utf-8")
    data = out / "results.json"
    rows = [{**asdict(r), "curve": [list(point) for point in r.curve]} for r in results]
    data.write_text(json.dumps(rows, indent=2) + "\n", "utf-8")
    return table, data, draw_curves(results, out / "nats-vs-interactions.png")
