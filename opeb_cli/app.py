"""The ``opeb`` command line: train, eval, viz, presets, envs and devices.

Bad input anywhere (unknown environment, preset, backend or config key, a wrong type or an
out-of-range value, a missing or foreign checkpoint) ends in one line on stderr and exit code 2,
handled once in :class:`_Group`. Backends, JAX and the plotting code are imported only inside the
commands that need them, so ``opeb --help``, ``opeb presets list`` and ``opeb envs list`` work
with neither JAX nor torch installed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

import backends
import environments
import presets
from opeb_cli import preflight, provenance
from opeb_cli.algos import check_backend
from opeb_cli.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from opeb_cli.distributed import DistributedSetupError
from opeb_cli.resolve import ConfigError, describe_validation_error, resolve_config
from opeb_cli.run_lock import RunLockError, refuse_if_training
from opeb_cli.skillset import Skillset
from opeb_cli.training import (
    RunDirError,
    TrainingFailed,
    TrainingInterrupted,
    check_run_dir,
    default_run_dir,
    follow_training,
    jsonable,
    latest_checkpoint,
    run_training,
    runs_root,
)

USER_ERRORS = (
    ConfigError,
    CheckpointError,
    RunDirError,
    backends.BackendUnavailableError,
    environments.UnknownEnvironmentError,
    presets.UnknownPresetError,
    DistributedSetupError,
    RunLockError,
    environments.NonFiniteActionError,
)

TRUST_ENV_HELP = (
    "Import the Python code (module:factory, gym:module:Env) that an environment read from a "
    "checkpoint, config file or gathered run names; without it only an --env you type is "
    "imported."
)
TrustEnv = Annotated[bool, typer.Option("--trust-env", help=TRUST_ENV_HELP)]


def _allow_code(envs: list[str], trust_env: bool) -> None:
    """Code runs only where the user asked for it: the --env values given, or --trust-env."""
    for name in envs:
        environments.allow_code(name)
    if trust_env:
        environments.allow_all_code()


class _Group(TyperGroup):
    """The root command group: turns the user's mistakes into one line and exit code 2."""

    def invoke(self, ctx: Any) -> Any:
        environments.forget_allowed_code()  # each command allows only its own --env
        try:
            return super().invoke(ctx)
        except USER_ERRORS as error:
            typer.echo(f"error: {error}", err=True)
            raise typer.Exit(2) from None
        except (FloatingPointError, TrainingFailed) as error:
            typer.echo(f"error: training stopped: {error}", err=True)
            raise typer.Exit(1) from None
        except TrainingInterrupted as stopped:
            raise typer.Exit(stopped.exit_code) from None


app = typer.Typer(
    cls=_Group,
    help="Off-Policy Empowerment Bandits: learn skills with high empowerment from replay.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_show_locals=False,
)
presets_app = typer.Typer(help="The shipped presets.", no_args_is_help=True)
envs_app = typer.Typer(help="The registered environments.", no_args_is_help=True)
viz_app = typer.Typer(help="Figures of a trained skillset.", no_args_is_help=True)
app.add_typer(presets_app, name="presets")
app.add_typer(envs_app, name="envs")
app.add_typer(viz_app, name="viz")


def _print_version(value: bool) -> None:
    if value:
        for line in provenance.version_lines():
            typer.echo(line)
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_print_version,
            is_eager=True,
            help="Print opeb's version and those of Python and the frameworks, then exit.",
        ),
    ] = False,
) -> None:
    """Off-Policy Empowerment Bandits: learn skills with high empowerment from replay."""


@app.command()
def train(
    env: Annotated[
        str | None,
        typer.Option(
            help="Environment (opeb envs list): a name, gym:ENV_ID[?key=value&...], "
            "or package.module:factory."
        ),
    ] = None,
    backend: Annotated[str | None, typer.Option(help="jax or torch.")] = None,
    algo: Annotated[
        str | None,
        typer.Option(help="opeb (default), or a baseline: eb, vic, gcrl (JAX backend only)."),
    ] = None,
    preset: Annotated[
        str | None, typer.Option(help="Preset (opeb presets list); default: the env's own.")
    ] = None,
    config_file: Annotated[
        Path | None, typer.Option("--config", help="YAML file of config keys.")
    ] = None,
    sets: Annotated[
        list[str] | None,
        typer.Option("--set", metavar="KEY.PATH=VALUE", help="Override one key (repeatable)."),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Training seed.")] = None,
    seeds: Annotated[
        str | None,
        typer.Option(
            metavar="LIST",
            help="Train several seeds, each into RUN/seed-N: 0-9, 0,3,7 or 0-2,5 (one process "
            "per seed, one per CPU core at a time).",
        ),
    ] = None,
    vectorise: Annotated[
        bool,
        typer.Option(
            help="With --seeds: train the seeds in this one process, vmapped over a seed axis "
            "(JAX backend, pathwise estimator).",
        ),
    ] = False,
    out: Annotated[
        Path | None, typer.Option(help="Run folder; default: runs/<env>-<estimator>-<time>.")
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            metavar="RUN_DIR_OR_CKPT",
            help="Continue a run exactly from its run.ckpt (or a kept checkpoints/*.ckpt).",
        ),
    ] = None,
    coordinator: Annotated[
        str | None,
        typer.Option(
            metavar="HOST:PORT",
            help="Several processes: process 0's address (default: JAX_COORDINATOR_ADDRESS, "
            "or torchrun's MASTER_ADDR:MASTER_PORT).",
        ),
    ] = None,
    num_processes: Annotated[
        int | None,
        typer.Option(
            help="Several processes: how many (default: JAX_NUM_PROCESSES or WORLD_SIZE)."
        ),
    ] = None,
    process_id: Annotated[
        int | None,
        typer.Option(help="Several processes: this one's index (default: JAX_PROCESS_ID or RANK)."),
    ] = None,
    tensorboard: Annotated[
        bool,
        typer.Option(help="Also write the metrics as TensorBoard event files in RUN/tensorboard/."),
    ] = False,
    trust_env: TrustEnv = False,
) -> None:
    """Train a skillset; writes config.yaml, metrics.jsonl and run.ckpt into the run folder.

    Ctrl-C (or SIGTERM) writes the checkpoint, prints where, and exits with code 130 (143).

    --algo eb|vic|gcrl trains one of the paper's baselines instead of OPEB (JAX backend only).

    --resume continues a run exactly, in its own folder, with its own config and random state.

    With --resume only budget.*, logging.* and the backend may change (--set budget.updates=N
    extends a run; --backend torch continues a JAX run under torch).

    With --resume, --env, --seed or --set values that change anything else are refused.

    With --resume, --preset, --config and --out are refused.

    metrics.jsonl loses its records newer than the checkpoint; then training appends to it.

    Several processes (hosts, GPUs) train one run with --coordinator, --num-processes and
    --process-id, or under torchrun; process 0 writes the run folder (opeb devices).

    --seeds trains every seed into --out/seed-N; --resume on such a folder resumes every seed.

    --seeds with --vectorise trains them in one process on one seed axis (JAX, pathwise).
    """
    flags = (coordinator, num_processes, process_id)
    _allow_code([env] if env is not None else [], trust_env)
    if tensorboard:
        from opeb_cli import tb_log

        tb_log.check_available()
    from opeb_cli import seeds as multi_seed

    if seeds is not None or (resume is not None and multi_seed.is_multi_seed(resume)):
        multi_seed.refuse_combinations(seeds=seeds, seed=seed, resume=resume, flags=flags)
        options = dict(
            env=env,
            backend=backend,
            algo=algo,
            preset=preset,
            config_file=config_file,
            sets=sets or [],
            out=out,
            console=Console(),
            child_flags=["--tensorboard"] if tensorboard else [],
            vectorise=vectorise,
        )
        if resume is not None:
            return multi_seed.resume_seeds(resume, **options)
        return multi_seed.train_seeds(seeds, **options)
    if vectorise:
        raise ConfigError(
            "--vectorise trains several seeds on one seed axis; give --seeds (e.g. --seeds 0-9)"
        )
    if resume is not None:
        from opeb_cli.resume import plan_resume

        plan = plan_resume(
            resume,
            sets or [],
            env=env,
            seed=seed,
            backend=backend,
            preset=preset,
            config_file=config_file,
            out=out,
        )
        if algo is not None and algo != plan.config.algo:
            raise ConfigError(
                f"--algo {algo}: the run was trained with --algo {plan.config.algo}, and a "
                "resumed run keeps its algorithm"
            )
        check_backend(plan.config)
        learner = backends.get_backend(plan.config.backend)
        learner.check()
        if _join_processes(plan.config.backend, *flags):
            run_training(
                plan.config, learner, plan.run_dir, Console(), resume=plan, tensorboard=tensorboard
            )
        else:
            follow_training(plan.config, learner, plan.run_dir, resume=plan)
        return
    config = resolve_config(env, preset, config_file, sets or [], seed, backend, algo)
    check_backend(config)
    preflight.check_fits(config, environments.get_environment(config.env))
    learner = backends.get_backend(config.backend)
    learner.check()
    run_dir = out if out is not None else default_run_dir(config)
    # Every process checks before they meet: afterwards process 0 creates the folder.
    check_run_dir(run_dir)
    if _join_processes(config.backend, *flags):
        run_training(config, learner, run_dir, Console(), tensorboard=tensorboard)
    else:
        follow_training(config, learner, run_dir)


def _join_processes(
    backend: str, coordinator: str | None, count: int | None, index: int | None
) -> bool:
    """Join the run's other processes, if any; whether this one is process 0 (it writes)."""
    from opeb_cli import distributed

    processes = distributed.resolve(backend, coordinator, count, index)
    distributed.start(backend, processes)
    return processes.main


@app.command("eval")
def evaluate(
    checkpoint: Annotated[Path, typer.Argument(help="run.ckpt, or the run folder holding it.")],
    samples: Annotated[int, typer.Option(help="Fresh skills to score (at least 20).")] = 50000,
    seed: Annotated[int, typer.Option(help="Evaluation seed (independent of training).")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    dump: Annotated[Path | None, typer.Option(help="Also write the samples to this .npz.")] = None,
    backend: Annotated[
        str | None,
        typer.Option(help="jax or torch: fits the posterior; default: the one that trained."),
    ] = None,
    fit: Annotated[
        str,
        typer.Option(
            help="The posterior fit: default (a Gaussian truncated to the skill cube; for "
            "images, its head then refined alone on the frozen encoder; "
            "docs/evaluation.md), legacy (the 8,000-step Gaussian fit of the numbers before it: "
            "about 4-5x slower, reads lower), short (the former fast default), polyak (flat "
            "observations: the default's Gaussian), long (images: 5,000 steps), maps, pixels and "
            "plain (images: earlier image defaults, newest first); NAME:key=value,... "
            "changes settings of one, e.g. default:max_steps=10000,min_steps=7600."
        ),
    ] = "default",
    trust_env: TrustEnv = False,
) -> None:
    """Measure I^V(Z; S_n) in nats with a fresh posterior (docs/evaluation.md); writes eval.json.

    On a folder of seeds (opeb train --seeds) evaluates every seed, then the statistics over them.
    """
    from opeb_cli import eval_limits, evaluation, posterior_fit, seed_eval, seeds
    from opeb_cli.eval_progress import reporter

    if seeds.is_multi_seed(checkpoint):
        options = dict(
            samples=samples, seed=seed, as_json=as_json, dump=dump, backend=backend, fit=fit
        )
        seed_eval.evaluate_seeds(checkpoint, **options)
        return

    _allow_code([], trust_env)
    ckpt, skillset, path = _open_skillset(checkpoint)
    try:  # refused before any rollout, so that no result is lost
        settings = posterior_fit.get_fit(fit, skillset.env.image_shape is not None)
        eval_limits.check_sample_count(skillset.env, samples)
        if dump is not None:
            eval_limits.check_dump_path(dump)
    except ValueError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(2) from None
    backend = backend or ckpt.meta.get("backend") or "jax"
    evaluation.check_backend(backend)  # an unknown or missing backend: before any rollout
    with reporter(Console(stderr=True)) as progress:
        result, data = evaluation.evaluate(skillset, samples, seed, backend, settings, progress)
    counters = ckpt.counters
    report = jsonable(
        {
            "nats": result.nats,
            "stderr": result.stderr,
            "exp_nats": result.exp_nats,
            "h_z": result.h_z,
            "h_z_given_sn": result.h_z_given_sn,
            "nats_per_coordinate": result.nats_per_coordinate,
            "skills_executed": counters.get("skills_executed"),
            "primitive_steps": counters.get("primitive_steps"),
            "train_seconds": counters.get("train_seconds"),
            "backend": ckpt.meta.get("backend"),
            "eval_backend": backend,
            "devices": counters.get("devices"),
            "env": skillset.env.name,
            "seed": seed,
            "samples": result.samples,
            "checkpoint": str(path),
            "fit": result.fit,
            "fit_steps": result.fit_steps,
            "best_step": result.best_step,
            "blend_colours": result.blend_colours,
            "uniform_weight": result.uniform_weight,
            "provenance": provenance.provenance(),
        }
    )
    try:
        refuse_if_training(path.parent, "eval.json is not written into it")
        (path.parent / "eval.json").write_text(json.dumps(report, indent=2) + "\n", "utf-8")
    except OSError as error:
        typer.echo(f"note: eval.json not written ({error.strerror})", err=True)
    except RunLockError as error:
        typer.echo(f"note: {error}", err=True)
    console = Console()
    if as_json:
        typer.echo(json.dumps(report))
    else:
        console.print(_eval_table(path, result, report, backend))
    if dump is not None:  # after the result is out: a failed dump loses nothing else
        try:
            evaluation.write_samples(dump, data)
        except OSError as error:
            reason = error.strerror or error
            typer.echo(f"error: samples not written to {dump} ({reason})", err=True)
            raise typer.Exit(1) from None
        if not as_json:
            console.print(f"samples: {dump}", markup=False, highlight=False, soft_wrap=True)


def _eval_table(path: Path, result: Any, report: dict[str, Any], backend: str) -> Table:
    """The table ``opeb eval`` prints."""
    table = Table(title=f"I^V(Z; S_n) of {path}", show_header=False)
    rows = [
        ("I^V (nats)", f"{result.nats:.3f} ± {result.stderr:.3f}"),
        ("exp(I^V) (skills told apart)", f"{result.exp_nats:.1f}"),
        ("H(Z) (nats)", f"{result.h_z:.3f}"),
        ("H(Z | S_n) (nats)", f"{result.h_z_given_sn:.3f}"),
        ("nats per skill coordinate", ", ".join(f"{v:.3f}" for v in result.nats_per_coordinate)),
        ("skills executed in training", _number(report["skills_executed"])),
        ("primitive steps in training", _number(report["primitive_steps"])),
        ("training wall time", _seconds(report["train_seconds"])),
        ("backend, devices", f"{report['backend']}, {report['devices'] or 'unknown'}"),
        ("posterior fitted with", backend),
        ("posterior fit", _fit_words(result)),
        ("environment", report["env"]),
        ("evaluation seed, samples", f"{report['seed']}, {result.samples:,}"),
    ]
    for name, value in rows:
        table.add_row(name, value)
    return table


@viz_app.command("entropies")
def viz_entropies(
    checkpoint: Annotated[
        Path | None, typer.Argument(help="run.ckpt or run folder; default: the latest run.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="PNG to write; default: entropies.png by the checkpoint.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the sampled skills.")] = 0,
    backend: Annotated[
        str | None,
        typer.Option(help="jax or torch: runs the policy; default: the one that trained."),
    ] = None,
    trust_env: TrustEnv = False,
) -> None:
    """Draw H(S_n), H(S_n | Z) and H(Z) with H(Z | S_n), as the paper's figures 6 to 9.

    Without CKPT: the latest finished run of the runs folder (runs/ or $OPEB_RUNS_DIR), named.
    """
    console = Console()
    _allow_code([], trust_env)
    if checkpoint is None:
        checkpoint = latest_checkpoint(runs_root())
        console.print(f"using the latest run: {checkpoint}", markup=False, highlight=False)
    ckpt, skillset, path = _open_skillset(checkpoint)
    if out is None:
        refuse_if_training(path.parent, "pass --out to draw it elsewhere")
    from backends.arrays import on_backend
    from opeb_cli import plots

    skillset = on_backend(skillset, backend or ckpt.meta.get("backend") or "jax")

    written = plots.draw_entropies(skillset, out or path.parent / "entropies.png", seed)
    console.print(f"wrote {written}", markup=False, highlight=False, soft_wrap=True)


@viz_app.command("curves")
def viz_curves(
    runs: Annotated[
        list[Path],
        typer.Argument(help="Run folders, or folders of seed-N/ runs (a line each: mean ± std)."),
    ],
    out: Annotated[
        Path | None, typer.Option(help="PNG to write; default: curves.png in the first folder.")
    ] = None,
) -> None:
    """Draw quick nats against updates and against skills executed, as the paper's figure 5."""
    from opeb_cli import curves

    written = curves.draw_curves(runs, out or runs[0] / "curves.png")
    Console().print(f"wrote {written}", markup=False, highlight=False, soft_wrap=True)


@app.command()
def devices(
    backend: Annotated[str, typer.Option(help="jax or torch.")] = "jax",
    preset: Annotated[
        str, typer.Option(help="Preset whose parameter-specific copies are split.")
    ] = "four-rooms-per-parameter",
    sets: Annotated[
        list[str] | None,
        typer.Option("--set", metavar="KEY.PATH=VALUE", help="Override one key (repeatable)."),
    ] = None,
) -> None:
    """The backend, its devices, the mesh or world size, and how a preset's copies split."""
    from opeb_cli import devices as device_info

    config = resolve_config(None, preset, None, sets or [], None, backend)
    backends.get_backend(config.backend)
    for line in device_info.report_lines(config, preset):
        typer.echo(line)


@app.command()
def report(
    env: Annotated[
        list[str] | None,
        typer.Option(help="Environment to train (repeatable); default four-rooms, none if --from."),
    ] = None,
    algo: Annotated[
        list[str] | None,
        typer.Option(help="Algorithm (repeatable): opeb, eb, vic, gcrl; default all four."),
    ] = None,
    seeds: Annotated[int, typer.Option(min=1, help="Seeds 0..N-1 per algorithm.")] = 3,
    samples: Annotated[int, typer.Option(min=20, help="Fresh skills per evaluation.")] = 20000,
    updates: Annotated[
        list[str] | None,
        typer.Option(metavar="ALGO=N", help="An algorithm's update budget (repeatable)."),
    ] = None,
    sets: Annotated[
        list[str] | None,
        typer.Option("--set", metavar="KEY.PATH=VALUE", help="Override a key in every run."),
    ] = None,
    gather: Annotated[
        list[Path] | None,
        typer.Option("--from", help="Also gather every run folder under this folder."),
    ] = None,
    out: Annotated[Path, typer.Option(help="Report folder (runs/ inside it).")] = Path("report"),
    trust_env: TrustEnv = False,
) -> None:
    """Train (or gather) seeds x algorithms x environments; write Table 1 and a nats plot.

    Writes table.md, results.json, statistics.json and nats-vs-interactions.png into --out; a
    run folder --out/runs/ENV/ALGO/seed-N that holds a run.ckpt is gathered, not trained again.

    Runs are grouped by env, algo and config without the seed; a copied run is counted once.
    """
    from opeb_cli import report as reporting

    console = Console()
    _allow_code(env or [], trust_env)
    envs = env if env is not None else ([] if gather else ["four-rooms"])
    budgets = reporting.parse_updates(updates or [])
    configs = reporting.plan_configs(
        envs, algo or list(reporting.ALGO_ORDER), list(range(seeds)), budgets, sets or []
    )
    for folder in gather or []:
        if not folder.is_dir():
            raise RunDirError(f"--from {str(folder)!r} is not a folder")
    folders = []
    for config in configs:
        folder = reporting.run_dir_of(out, config.env, config.algo, config.seed)
        reporting.ensure_trained(config, folder, console)
        folders.append(folder)
    for folder in gather or []:
        folders += [path for path in reporting.find_runs(folder) if path not in folders]
    folders = reporting.unique_runs(folders, Console(stderr=True))
    if not folders:
        raise RunDirError("nothing to report: no runs to train and none found under --from")
    results = [reporting.load_result(folder, samples, console) for folder in folders]
    table, *written = reporting.write_report(results, out)
    typer.echo(table.read_text("utf-8"))
    for path in (table, *written):
        console.print(f"wrote {path}", markup=False, highlight=False, soft_wrap=True)


@presets_app.command("list")
def presets_list(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON list.")] = False,
) -> None:
    """Name, environment, estimator, policy size, budget and description of every preset."""
    from opeb_cli import listing

    listing.print_rows(listing.preset_rows(), listing.PRESET_COLUMNS, as_json, Console())


@presets_app.command("show")
def presets_show(name: Annotated[str, typer.Argument(help="Preset name.")]) -> None:
    """The full config a preset resolves to, over the defaults, as YAML with each key's meaning."""
    from opeb_cli import listing

    config = resolve_config(None, name, None, [], None, None)
    typer.echo(listing.commented_yaml(config), nl=False)


@envs_app.command("list")
def envs_list(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON list.")] = False,
) -> None:
    """Name, source, sizes and description of every environment (built-in, plug-in, Gymnasium)."""
    from opeb_cli import listing

    listing.print_rows(listing.env_rows(), listing.ENV_COLUMNS, as_json, Console())


@envs_app.command("check")
def envs_check(
    name: Annotated[
        str,
        typer.Argument(help="A name of opeb envs list, gym:ENV_ID[?options] or module:factory."),
    ],
) -> None:
    """Validate an environment as SB3's check_env does; exit code 1 if a check fails.

    Checks sizes, bounds, noise, shapes and dtypes, finite outputs, the same s_n for the same
    noise, the error for NaN actions and, for a pure environment, jax.jit (if JAX is installed).
    """
    from environments.check import check_environment

    environments.allow_code(name)  # the user named it: importing it is what they asked for
    env = environments.get_environment(name)
    findings = check_environment(env)
    table = Table("check", "result", "what it found", title=f"opeb envs check {name}")
    marks = {True: "pass", False: "FAIL", None: "skipped"}
    for finding in findings:
        table.add_row(finding.check, marks[finding.passed], finding.detail)
    Console(width=max(Console().width, 120)).print(table)
    failed = [finding for finding in findings if finding.passed is False]
    if failed:
        typer.echo(
            f"{name}: {len(failed)} of {len(findings)} checks failed; first: "
            f"{failed[0].check}: {failed[0].detail}",
            err=True,
        )
        raise typer.Exit(1)
    typer.echo(f"{name}: all {len(findings)} checks passed")


def _open_skillset(path: Path) -> tuple[Checkpoint, Skillset, Path]:
    """The checkpoint at ``path`` (a file or a run folder), its skillset and the file's path."""
    checkpoint = load_checkpoint(path)
    file = path / "run.ckpt" if path.is_dir() else path
    try:
        skillset = Skillset.from_checkpoint(checkpoint)
    except KeyError:
        raise CheckpointError(f"{str(file)!r} holds no config") from None
    except ValidationError as error:
        raise CheckpointError(f"{str(file)!r}: {describe_validation_error(error)}") from None
    return checkpoint, skillset, file


def _fit_words(result: Any) -> str:
    name = result.fit.get("name", "unknown")
    words = f"{name}: {result.fit_steps:,} steps, kept step {result.best_step:,}"
    weight = result.uniform_weight
    return f"{words}, mixed with the uniform at {weight:g}" if weight else words


def _number(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) else "unknown"


def _seconds(value: Any) -> str:
    return f"{value:.0f} s" if isinstance(value, int | float) else "unknown"


def main() -> None:
    """The console script ``opeb``."""
    app()
