"""``opeb report``: seeds x algorithms x environments, trained or gathered, in the paper's Table 1.

Each run lives in ``<out>/runs/<env>/<algo>/seed-<N>``. A folder that already holds a
``run.ckpt`` is gathered as it is (delete it to train it again); otherwise it is trained with the
environment's preset, ``--algo``, ``--seed``, the report's budget for that algorithm
(:data:`REPORT_UPDATES`, ``--updates ALGO=N``) and the user's ``--set`` values. A run without an
``eval.json`` of at least ``--samples`` skills by the default fit is then scored by the
evaluation protocol (:mod:`opeb_cli.evaluation`, evaluation seed 0, the default fit). Run folders
from elsewhere join with ``--from``.

Runs are grouped by environment, algorithm and resolved config with the seed removed: runs of
one environment and algorithm whose configs differ otherwise (another budget, say) are separate
groups, shown as "config 1", "config 2", ... with the keys that differ. A run is counted once:
run folders whose checkpoints hold the same arrays (a copied folder, under any name) are
fingerprinted by those arrays (:func:`fingerprint`), and all but the first are skipped with a
warning.

Outputs in ``<out>``: ``table.md`` (mean and sample standard deviation of nats over seeds, with
the skills executed and primitive steps beside each entry, the interactions each algorithm needed
to reach the highest level every seed of both reached, and a table of the statistics over seeds
of :mod:`opeb_cli.stats`: mean ± std, the worst seed, the IQM and 95% stratified-bootstrap
intervals), ``results.json`` (every run's numbers), ``statistics.json`` (each group's statistics)
and ``nats-vs-interactions.png`` (quick-evaluation nats during training and the final evaluation,
against skills executed on a log scale, mean and standard deviation over seeds per algorithm).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from opeb_cli import stats
from opeb_cli.checkpoint import load_checkpoint
from opeb_cli.config import Config
from opeb_cli.metrics_log import read_records
from opeb_cli.resolve import ConfigError
from opeb_cli.resume import changed_keys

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
    config: dict[str, Any] = field(default_factory=dict)  # the resolved config, seed included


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


def is_default_fit(fit: dict[str, Any]) -> bool:
    """Whether an ``eval.json``'s ``fit`` is the current default fit, setting for setting.

    A setting the record lacks (one added to the fits after it was written) counts at its
    neutral value, the one that reproduces the fits from before it, so a flat evaluation stays
    current when only the image fits gained a setting."""
    import dataclasses

    from opeb_cli import posterior_fit

    neutral = {
        field.name: field.default
        for field in dataclasses.fields(posterior_fit.FitSettings)
        if field.default is not dataclasses.MISSING
    }
    completed = {**neutral, **fit}
    defaults = (posterior_fit.DEFAULT, posterior_fit.DEFAULT_IMAGES)
    return any(completed == settings.summary() for settings in defaults)


def ensure_evaluated(run_dir: Path, samples: int, console: Console) -> dict[str, Any]:
    """The run's ``eval.json`` (written by the protocol here when missing or smaller)."""
    path = run_dir / "eval.json"
    if path.exists():
        found = json.loads(path.read_text("utf-8"))
        fit = found.get("fit") if isinstance(found.get("fit"), dict) else {}
        # only evaluations of today's default fit are compared: another fit (or the default
        # of an earlier version, whose settings differ) reads other nats
        if int(found.get("samples", 0)) >= samples and is_default_fit(fit):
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
    curve = []
    for row in read_records(run_dir):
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
        config=dict(config),
    )


# Keys that never change what a run computes: its seed (what the groups are over) and its
# preset's prose description.
NOT_COMPARED = ("seed", "description")


def comparable(config: dict[str, Any]) -> dict[str, Any]:
    """A resolved config as today's code resolves it, without what cannot change the computation.

    Keys added to the config since a run was trained take their defaults (a run from before
    ``policy.centre_outputs`` existed computed what its default computes); then the seed, the
    description, and the ``paper`` section unless the run's estimator is ``paper`` (the other
    estimators never read it) are dropped. A config today's code cannot read stays as it was.
    """
    try:
        config = Config.model_validate(config).model_dump(mode="json")
    except ValueError:
        config = dict(config)
    ignored = NOT_COMPARED if config.get("estimator") == "paper" else (*NOT_COMPARED, "paper")
    return {key: value for key, value in config.items() if key not in ignored}


def config_id(config: dict[str, Any]) -> str:
    """A short hash of :func:`comparable`: equal for the seeds of one run."""
    rest = comparable(config)
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode("utf-8")).hexdigest()[:12]


def group(results: list[RunResult]) -> dict[tuple[str, str], list[list[RunResult]]]:
    """Results by ``(env, algo)``, then by config without the seed (in order of first
    appearance): one list of runs, sorted by seed, per config."""
    groups: dict[tuple[str, str], dict[str, list[RunResult]]] = {}
    for result in results:
        configs = groups.setdefault((result.env, result.algo), {})
        configs.setdefault(config_id(result.config), []).append(result)
    return {
        key: [sorted(runs, key=lambda r: r.seed) for runs in configs.values()]
        for key, configs in groups.items()
    }


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof=1; ``None`` for one seed), as :mod:`stats`."""
    return stats.mean([values]), stats.std(values)


def _plus(std: float | None) -> str:
    return "n/a" if std is None else f"{std:.2f}"


def fingerprint(run_dir: Path) -> str:
    """A hash of every array of the run's checkpoint (names, dtypes, shapes and values)."""
    digest = hashlib.sha256()
    arrays = load_checkpoint(run_dir).arrays
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def unique_runs(folders: list[Path], warnings: Console) -> list[Path]:
    """``folders`` without repeats: the same folder twice is dropped silently, a folder whose
    checkpoint holds the same arrays as an earlier one's (a copy) with a warning."""
    kept: list[Path] = []
    seen_paths: set[Path] = set()
    seen: dict[str, Path] = {}
    for folder in folders:
        resolved = folder.resolve()
        if resolved in seen_paths:
            continue
        seen_paths.add(resolved)
        key = fingerprint(folder)
        if key in seen:
            warnings.print(
                f"warning: {folder} holds the same checkpoint as {seen[key]} (a copy?); "
                "counted once",
                markup=False,
                highlight=False,
                soft_wrap=True,
            )
            continue
        seen[key] = folder
        kept.append(folder)
    return kept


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


Groups = dict[tuple[str, str], list[list[RunResult]]]


def _rows(groups: Groups, env: str) -> list[dict[str, list[RunResult]]]:
    """The table rows of ``env``: row ``i`` holds each algorithm's ``i``-th config's runs."""
    count = max((len(variants) for (e, _), variants in groups.items() if e == env), default=0)
    return [
        {algo: variants[i] for (e, algo), variants in groups.items() if e == env
         and i < len(variants)}
        for i in range(count)
    ]  # fmt: skip


def _label(env: str, index: int, rows: int) -> str:
    return f"`{env}`" if rows == 1 else f"`{env}` (config {index + 1})"


def table_markdown(results: list[RunResult]) -> str:
    """The paper's Table 1 over ``results``, interactions beside each entry, and the ratios."""
    groups = group(results)
    envs = list(dict.fromkeys(result.env for result in results))
    algos = [algo for algo in ALGO_ORDER if any(key[1] == algo for key in groups)]
    header = "| task | " + " | ".join(ALGO_TITLES[algo] for algo in algos) + " |"
    lines = [header, "| --- |" + " --- |" * len(algos)]
    for env in envs:
        rows = _rows(groups, env)
        for index, row in enumerate(rows):
            cells = []
            for algo in algos:
                runs = row.get(algo)
                if not runs:
                    cells.append("")
                    continue
                mean, std = mean_std([run.nats for run in runs])
                skills = np.mean([run.skills_executed for run in runs])
                steps = np.mean([run.primitive_steps for run in runs])
                cells.append(
                    f"{mean:.2f} ± {_plus(std)} ({_count(skills)} skills, {_count(steps)} steps, "
                    f"{len(runs)} seeds)"
                )
            lines.append(f"| {_label(env, index, len(rows))} | " + " | ".join(cells) + " |")
    lines += ["", *_ratio_lines(groups, envs)]
    configs = _config_lines(groups, envs)
    lines += ["", *configs] if configs else []
    lines += [
        "",
        "Nats: `opeb eval`'s protocol (evaluation seed 0) on each seed's final skillset, mean ± "
        "sample standard deviation (ddof=1) over seeds; skills and primitive steps: the "
        "environment interactions of training, mean over seeds.",
        "",
        *statistics_markdown(results),
    ]
    return "\n".join(lines).rstrip() + "\n"


def _config_lines(groups: Groups, envs: list[str]) -> list[str]:
    """What each later config of an environment and algorithm changes from its first."""
    lines = []
    for env in envs:
        for algo in ALGO_ORDER:
            variants = groups.get((env, algo), [])
            for index, runs in enumerate(variants[1:], start=1):
                base, other = (comparable(found[0].config) for found in (variants[0], runs))
                changes = "; ".join(
                    f"{key} {before!r} -> {after!r}"
                    for key, before, after in changed_keys(base, other)
                )
                lines.append(
                    f"- `{env}` (config {index + 1}), {ALGO_TITLES[algo]}: differs from config 1 "
                    f"in {changes or 'nothing but key order'}."
                )
    return lines


def group_statistics(results: list[RunResult]) -> list[dict[str, Any]]:
    """Each group's (environment, algorithm, config) statistics over seeds, as JSON values."""
    rows = []
    for (env, algo), variants in group(results).items():
        for index, runs in enumerate(variants):
            summary = stats.summarize([[run.nats for run in runs]])
            worst = min(runs, key=lambda run: run.nats)
            rows.append({
                "env": env,
                "algo": algo,
                "config": index + 1,
                "config_id": config_id(runs[0].config),
                "training_seeds": [run.seed for run in runs],
                "nats": [run.nats for run in runs],
                "run_dirs": [run.run_dir for run in runs],
                **summary,
                "worst_seed": worst.seed,
            })  # fmt: skip
    return rows


def statistics_markdown(results: list[RunResult]) -> list[str]:
    """The statistics over seeds of every group, as a markdown table and a note."""

    def interval(value: list[float] | None) -> str:
        return "n/a" if value is None else f"[{value[0]:.2f}, {value[1]:.2f}]"

    rows = group_statistics(results)
    counts = {(row["env"], row["algo"]) for row in rows if row["config"] > 1}
    many = {row["env"] for row in rows if (row["env"], row["algo"]) in counts}
    lines = [
        "| task | algorithm | seeds | mean ± std | worst (seed) | IQM | 95% CI of the mean | "
        "95% CI of the IQM |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        label = _label(row["env"], row["config"] - 1, 2 if row["env"] in many else 1)
        lines.append(
            f"| {label} | {ALGO_TITLES[row['algo']]} | {row['seeds']} | "
            f"{row['mean']:.2f} ± {_plus(row['std'])} | {row['worst']:.2f} ({row['worst_seed']}) "
            f"| {row['iqm']:.2f} | {interval(row['ci_mean'])} | {interval(row['ci_iqm'])} |"
        )
    lines += [
        "",
        "Statistics over training seeds (`opeb_cli/stats.py`): std is the sample standard "
        "deviation (ddof=1); IQM the interquartile mean (25% trimmed mean); the intervals are "
        f"percentile intervals of {stats.REPS:,} bootstrap resamples of the seeds (seeded, "
        "deterministic).",
    ]
    return lines


def _ratio_lines(groups: Groups, envs: list[str]) -> list[str]:
    lines = []
    for env in envs:
        rows = _rows(groups, env)
        for index, row in enumerate(rows):
            opeb = row.get("opeb")
            if not opeb:
                continue
            opeb_skills = float(np.mean([run.skills_executed for run in opeb]))
            for algo in ALGO_ORDER[1:]:
                other = row.get(algo)
                if not other:
                    continue
                other_skills = float(np.mean([run.skills_executed for run in other]))
                level = min(best_nats(run) for run in [*opeb, *other])
                mine, theirs = skills_to_reach(opeb, level), skills_to_reach(other, level)
                text = (
                    f"- {_label(env, index, len(rows))}, {ALGO_TITLES[algo]} / OPEB skills "
                    f"executed in training: {_count(other_skills)} / {_count(opeb_skills)} = "
                    f"{other_skills / opeb_skills:.3g}"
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
            variants = groups.get((env, algo), [])
            for index, runs in enumerate(variants):
                name = ALGO_TITLES[algo] + (f" (config {index + 1})" if len(variants) > 1 else "")
                _draw_group(ax, runs, colours[algo], ["-", "--", ":", "-."][index % 4], name)
        ax.set_xscale("log")
        ax.set_xlabel("environment interactions (skills executed)")
        ax.set_ylabel("I^V(Z; S_n) (nats)")
        ax.set_title(f"{env}: nats vs interactions")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=9)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_path, dpi=110)
    return out_path


def _draw_group(ax: Any, runs: list[RunResult], colour: str, style: str, name: str) -> None:
    """One group's mean curve with its band (± sample std) and its final evaluation."""
    length = min(len(run.curve) for run in runs)
    if length:
        skills = np.mean([[p[0] for p in run.curve[:length]] for run in runs], axis=0)
        nats = np.asarray([[p[1] for p in run.curve[:length]] for run in runs])
        band = nats.std(0, ddof=1) if len(runs) > 1 else np.zeros(length)
        ax.plot(skills, nats.mean(axis=0), color=colour, ls=style, marker=".", label=None)
        ax.fill_between(
            skills, nats.mean(0) - band, nats.mean(0) + band, color=colour, alpha=0.2, lw=0
        )
    mean, std = mean_std([run.nats for run in runs])
    ax.errorbar(
        np.mean([run.skills_executed for run in runs]),
        mean,
        yerr=0.0 if std is None else std,
        color=colour,
        marker="*",
        markersize=12,
        capsize=4,
        ls="none",
        label=f"{name} (final: {mean:.2f} ± {_plus(std)})",
    )


def find_runs(folder: Path) -> list[Path]:
    """Every run folder (one holding a ``run.ckpt``) under ``folder``, sorted."""
    return sorted(path.parent for path in folder.glob("**/run.ckpt"))


def write_report(results: list[RunResult], out: Path) -> tuple[Path, ...]:
    """``table.md``, ``results.json``, ``statistics.json`` and ``nats-vs-interactions.png``."""
    out.mkdir(parents=True, exist_ok=True)
    table = out / "table.md"
    table.write_text(table_markdown(results), "utf-8")
    data = out / "results.json"
    rows = [{**asdict(r), "curve": [list(point) for point in r.curve]} for r in results]
    data.write_text(json.dumps(rows, indent=2) + "\n", "utf-8")
    statistics = out / "statistics.json"
    statistics.write_text(json.dumps(group_statistics(results), indent=2) + "\n", "utf-8")
    return table, data, statistics, draw_curves(results, out / "nats-vs-interactions.png")
