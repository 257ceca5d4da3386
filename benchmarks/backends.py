"""Time the torch backend against the JAX backend, side by side in one process.

    python benchmarks/backends.py                      # per-parameter update vs |theta|
    python benchmarks/backends.py --pathwise           # + the default four-rooms update
    python benchmarks/backends.py --vmap               # batched matmuls vs torch.func.vmap
    python benchmarks/backends.py --time-to-nats 5.5   # train four-rooms with both backends

Per-update mode: for policy hidden widths giving ``|theta|`` of about 200, 500, 1,000 and 2,000
(the ``four-rooms-per-parameter`` preset otherwise), one per-parameter update of ``|theta| + 1``
copies is timed for each backend after a warm-up (compilation) update; the backends alternate
update by update, so both see the same load from other processes, and the median of
``--repeats`` updates is reported with the torch/JAX ratio. Only phase 2 is timed, from a
learner after two interaction phases: JAX's jitted update (from that state each time, a fresh
key), torch's draws and update (continuing the learner).

``--time-to-nats`` trains the ``four-rooms`` preset (pathwise) once per backend, one after the
other, stopped by a time budget of ``--seconds`` (default 300; the default run passes 5.5 nats
long before its 2,000 updates, whose step-size schedule is kept), with a quick independent
evaluation every ``--quick-every`` updates, and prints when each first reached the target
(``train_seconds`` of the run: compilation and the quick evaluations, each with its backend's
posterior fit, included).

Torch runs with ``OPEB_TORCH_THREADS`` intra-op threads (default 1) and compiled steps
(``OPEB_TORCH_COMPILE``, default on); JAX with its defaults. Not a test: minutes, not seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import presets  # noqa: E402
from backends.core import count_parameters  # noqa: E402
from opeb_cli.config import Config, policy_sizes_of  # noqa: E402

WIDTHS = (13, 32, 66, 133)


def config_for(preset: str, hidden: int | None = None, **sections: dict) -> Config:
    raw = presets.load(preset)
    if hidden is not None:
        raw["policy"] = {**raw.get("policy", {}), "hidden": [hidden]}
    for name, values in sections.items():
        raw[name] = {**raw.get(name, {}), **values}
    return Config.model_validate(raw)


def jax_update(config: Config) -> Callable[[], None]:
    """One JAX phase 2 from a learner after two interaction phases, as a timed callable."""
    import jax

    from backends.jax.learner import Learner

    learner = Learner(config)
    learner.interact()
    learner.interact()
    start = learner.state

    def run() -> None:
        state, metrics = learner.update(start, learner._next_key())
        jax.block_until_ready((state, metrics))

    return run


def torch_update(config: Config) -> Callable[[], None]:
    """One torch phase 2 (draws and update) of a learner after two interaction phases, timed."""
    from backends.torch.learner import Learner

    learner = Learner(config)
    learner.interact()
    learner.interact()

    def run() -> None:
        draws = learner.estimator.draw(learner.generator, learner.state)
        float(learner.estimator.update(learner.state, draws)["reward"])

    return run


def side_by_side(runs: dict[str, Callable[[], None]], repeats: int) -> dict[str, dict]:
    """Warm up each callable once, then alternate them ``repeats`` times; seconds per call."""
    out: dict[str, dict] = {}
    for name, run in runs.items():
        started = time.perf_counter()
        run()
        out[name] = {"first": time.perf_counter() - started, "times": []}
    for _ in range(repeats):
        for name, run in runs.items():
            started = time.perf_counter()
            run()
            out[name]["times"].append(time.perf_counter() - started)
    for result in out.values():
        result["median"] = statistics.median(result["times"])
    return out


def per_update(widths: tuple[int, ...], repeats: int) -> list[dict]:
    rows = []
    print("per-parameter update (four-rooms-per-parameter preset), median of "
          f"{repeats}, seconds", flush=True)
    print(f"{'|theta|':>8} {'copies':>7} {'jax':>9} {'torch':>9} {'torch/jax':>10} "
          f"{'jax first':>10} {'torch first':>12}", flush=True)
    for hidden in widths:
        config = config_for("four-rooms-per-parameter", hidden)
        from environments import get_environment

        n_theta = count_parameters(policy_sizes_of(config, get_environment(config.env)))
        timed = side_by_side({"jax": jax_update(config), "torch": torch_update(config)}, repeats)
        row = {"n_theta": n_theta, **{k: v["median"] for k, v in timed.items()},
               "jax_first": timed["jax"]["first"], "torch_first": timed["torch"]["first"]}
        row["ratio"] = row["torch"] / row["jax"]
        rows.append(row)
        print(f"{n_theta:>8} {n_theta + 1:>7} {row['jax']:>9.3f} {row['torch']:>9.3f} "
              f"{row['ratio']:>10.2f} {row['jax_first']:>10.1f} {row['torch_first']:>12.1f}",
              flush=True)
    return rows


def pathwise_update(repeats: int) -> dict:
    config = config_for("four-rooms")
    timed = side_by_side({"jax": jax_update(config), "torch": torch_update(config)}, repeats)
    ratio = timed["torch"]["median"] / timed["jax"]["median"]
    print(f"pathwise update (four-rooms preset), median of {repeats}: "
          f"jax {timed['jax']['median'] * 1e3:.1f} ms, torch {timed['torch']['median'] * 1e3:.1f}"
          f" ms, torch/jax {ratio:.2f} (first call: jax {timed['jax']['first']:.1f} s, "
          f"torch {timed['torch']['first']:.1f} s)", flush=True)
    return {name: value["median"] for name, value in timed.items()} | {"ratio": ratio}


def vmap_against_batched(hidden: int, repeats: int) -> dict:
    """One copies' step: the learner's batched matmuls against ``torch.func.vmap`` of one copy."""
    import torch

    from backends.torch import draws as draw_lib
    from backends.torch import networks, optim
    from backends.torch.learner import Learner

    config = config_for("four-rooms-per-parameter", hidden)
    learner = Learner(config)
    learner.interact()
    learner.interact()
    state, estimator = learner.state, learner.estimator
    draws = draw_lib.at(estimator.draw(learner.generator, state)["copies"], 0)
    names = networks.trainable_names(state.nets)
    params = networks.stack_copies(networks.flatten(state.nets, names), estimator.n_copies)
    kl_params = networks.stack_copies(
        networks.flatten(state.nets, ("kl_critic",)), estimator.n_copies
    )
    opt, kl_opt = optim.init(params), optim.init(kl_params)
    step = estimator.copy_step
    single = dataclasses.replace(estimator.copy_rule, foreach=False)
    shared = (state.theta, state.log_side, state.replay.a, state.replay.s_n, state.obs_stats)
    inputs = (params, kl_params, opt, kl_opt, estimator.kappa, estimator.directions,
              estimator.side_directions)
    opt_dims = (None, 0, 0)
    vmapped = torch.func.vmap(
        single, in_dims=(0, 0, opt_dims, opt_dims, 0, 0, 0, None, None, None, None, None, 0),
        out_dims=(0, 0, opt_dims, opt_dims, 0, 0),
    )
    if os.environ.get("OPEB_TORCH_COMPILE", "1") != "0":
        vmapped = torch.compile(vmapped, dynamic=False)

    def batched() -> None:
        step(*inputs, *shared, draws)

    def mapped() -> None:
        vmapped(*inputs, *shared, draws)

    timed = side_by_side({"batched": batched, "vmap": mapped}, repeats)
    ratio = timed["vmap"]["median"] / timed["batched"]["median"]
    print(f"one copies' step, {estimator.n_copies} copies: batched matmuls "
          f"{timed['batched']['median'] * 1e3:.1f} ms, torch.func.vmap "
          f"{timed['vmap']['median'] * 1e3:.1f} ms, vmap/batched {ratio:.2f}", flush=True)
    return {name: value["median"] for name, value in timed.items()} | {"ratio": ratio}


def time_to_nats(target: float, quick_every: int, seconds: float) -> dict:
    """Train the four-rooms preset with each backend; when did quick nats first reach target?"""
    out = {}
    for backend in ("jax", "torch"):
        run = Path(tempfile.mkdtemp(prefix=f"opeb-bench-{backend}-")) / "run"
        command = [sys.executable, "-m", "opeb_cli", "train", "--env", "four-rooms",
                   "--backend", backend, "--out", str(run),
                   "--set", f"logging.quick_eval_every={quick_every}",
                   "--set", f"budget.seconds={seconds:g}"]
        started = time.perf_counter()
        subprocess.run(command, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - started
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        quick = [(row["train_seconds"], row["updates"], row["quick_nats"])
                 for row in rows if row.get("quick_nats") is not None]
        reached = next(((s, u, n) for s, u, n in quick if n >= target), None)
        out[backend] = {"run": str(run), "wall": wall, "quick": quick, "reached": reached}
        if reached:
            at, update, nats = reached
            summary = f"reached {nats:.2f} nats at {at:.0f} s (update {update})"
        else:
            summary = f"did not reach {target:.1f} nats"
        if quick:
            summary += f"; last quick eval {quick[-1][2]:.2f} nats at {quick[-1][0]:.0f} s"
        print(f"{backend}: {summary}; process wall {wall:.0f} s; run {run}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--widths", type=int, nargs="*", default=list(WIDTHS))
    parser.add_argument("--pathwise", action="store_true", help="also time the default update")
    parser.add_argument("--vmap", action="store_true", help="batched matmuls vs torch.func.vmap")
    parser.add_argument("--time-to-nats", type=float, default=None, metavar="NATS")
    parser.add_argument("--quick-every", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=300,
                        help="time budget of each --time-to-nats run (the preset's 2,000-update "
                        "schedule is kept)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    import torch

    from backends.torch import runtime

    threads = runtime.configure_threads()
    print(f"torch {torch.__version__}, {threads} thread(s), compile "
          f"{'on' if runtime.compile_enabled() else 'off'}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    results: dict = {}
    if args.time_to_nats is not None:
        results["time_to_nats"] = time_to_nats(args.time_to_nats, args.quick_every, args.seconds)
    else:
        if args.vmap:
            results["vmap"] = vmap_against_batched(32, args.repeats)
        if args.pathwise:
            results["pathwise"] = pathwise_update(max(args.repeats, 10))
        if args.widths:
            results["per_parameter"] = per_update(tuple(args.widths), args.repeats)
    print(f"load average at the end: {os.getloadavg()[0]:.1f}", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
