"""What one update of the paper's family costs, by component, and what that projects to.

    python benchmarks/paper_cost.py                          # four-rooms-paper
    python benchmarks/paper_cost.py --preset qr-nav-paper --repeats 3
    python benchmarks/paper_cost.py --preset four-rooms-pick-place-per-parameter
    python benchmarks/paper_cost.py --devices 8 --updates 800 --json out.json

A ``paper`` or ``per-parameter`` update is one jitted function, so its components are timed by
difference: beside the preset's update, the same update with one component's step count doubled
(the copies' ``paper.inner_steps`` or ``per_parameter.inner_steps``, the shared reward
functions' ``reward.inner_steps``, and for ``paper`` the outer critic's ``paper.outer_steps``)
is timed in the same run, alternating update by update from the
same state (as ``benchmarks/backends.py`` does), so every variant sees the same load. A
component's cost in the preset's update is the extra time of its doubled variant (it ran its
steps twice), printed as measured: one cheaper than the timing noise (the spread of the
update's repeats, printed beside it) can come out negative; what is left of the update (the
actors, the outer critic's targets, the autodiff reference gradients and the diagnostics) is
the rest. Phase 1 (acting and executing ``interaction.skills_per_phase`` skills, storing and
measuring them) is timed apart.

The projection spreads the copies over ``--devices`` devices, as the paper does with 8 GPUs
(its section 3.3 and appendix D; "8 RTX 4090 GPUs ... a short 1-2 hour period"), and keeps
everything else on one: ``phase 1 + shared + outer + rest + copies / devices`` per update,
times ``--updates``. It assumes each device runs its share of the copies no slower than this
machine runs all of them per copy, so for a GPU it is an upper bound on the time, not an
estimate of it. Not a test: minutes, not seconds. Absolute times are this machine's.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _timing_helpers():
    """``benchmarks/backends.py`` (its name is the repository's package's, so loaded by path)."""
    spec = importlib.util.spec_from_file_location(
        "backend_timing", REPO / "benchmarks" / "backends.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_helpers = _timing_helpers()
config_for, jax_update, side_by_side = (
    _helpers.config_for,
    _helpers.jax_update,
    _helpers.side_by_side,
)

COMPONENTS = {  # estimator -> name -> (config section, key): the step count doubled in its variant
    "paper": {
        "copies": ("paper", "inner_steps"),
        "shared reward": ("reward", "inner_steps"),
        "outer critic": ("paper", "outer_steps"),
    },
    "per-parameter": {
        "copies": ("per_parameter", "inner_steps"),
        "shared reward": ("reward", "inner_steps"),
    },
}


def variant(preset: str, component: str | None):
    """The preset's config, or with ``component``'s step count doubled."""
    base = config_for(preset)
    if component is None:
        return base
    section, key = COMPONENTS[base.estimator][component]
    steps = getattr(getattr(base, section), key)
    return config_for(preset, **{section: {key: 2 * steps}})


def phase_one_seconds(preset: str, repeats: int) -> float:
    """Median seconds of one interaction phase (act, execute, store and measure)."""
    import jax

    from backends.jax.learner import Learner

    learner = Learner(variant(preset, None))
    learner.interact()  # compiles
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        learner.interact()
        jax.block_until_ready(learner.state)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def measure(preset: str, repeats: int) -> dict:
    """Seconds of the preset's update, of each component in it and of phase 1."""
    base = variant(preset, None)
    if base.estimator not in COMPONENTS:
        raise SystemExit(
            f"error: {preset} has estimator {base.estimator}, not paper or per-parameter"
        )
    components = COMPONENTS[base.estimator]
    runs = {"update": jax_update(base)}
    for component in components:
        runs[component] = jax_update(variant(preset, component))
    timed = side_by_side(runs, repeats)
    update = timed["update"]["median"]
    # as measured: a component cheaper than the timing noise can come out negative
    parts = {name: timed[name]["median"] - update for name in components}
    parts["rest"] = update - sum(parts.values())
    times = timed["update"]["times"]
    from backends.core import count_parameters
    from environments import get_environment
    from opeb_cli.config import policy_sizes_of

    n_theta = count_parameters(policy_sizes_of(base, get_environment(base.env)))
    section, key = components["copies"]
    copy_steps = getattr(getattr(base, section), key)
    n_copies = n_theta + (1 if base.estimator == "per-parameter" else 0)  # + the skill side's
    return {
        "preset": preset,
        "estimator": base.estimator,
        "n_theta": n_theta,
        "n_copies": n_copies,
        "repeats": repeats,
        "update_seconds": update,
        "first_call_seconds": timed["update"]["first"],
        "update_spread_seconds": max(times) - min(times),
        "components_seconds": parts,
        "phase_one_seconds": phase_one_seconds(preset, repeats),
        "copy_step_seconds": parts["copies"] / (copy_steps * n_copies),
    }


def project(result: dict, devices: int, updates: int) -> dict:
    """Seconds per update and for ``updates`` updates with the copies over ``devices``."""
    here = result["phase_one_seconds"] + result["update_seconds"]
    copies = result["components_seconds"]["copies"]  # the components sum to the update
    per_update = {"here": here, f"{devices} devices": here - copies + copies / devices}
    return {
        "devices": devices,
        "updates": updates,
        "seconds_per_update": per_update,
        "minutes": {name: value * updates / 60 for name, value in per_update.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="four-rooms-paper")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--devices", type=int, default=8, help="devices of the projection")
    parser.add_argument("--updates", type=int, default=None, help="default: the preset's")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    result = measure(args.preset, args.repeats)
    updates = args.updates or variant(args.preset, None).budget.updates
    result["projection"] = project(result, args.devices, updates)
    update = result["update_seconds"]
    print(
        f"{args.preset} ({result['estimator']}): |theta| {result['n_theta']} "
        f"({result['n_copies']} copies), median of "
        f"{args.repeats} (seconds on this machine; first call, with compilation, "
        f"{result['first_call_seconds']:.1f} s)"
    )
    print(f"  phase 1 (act, execute, store)  {result['phase_one_seconds']:8.3f}")
    print(
        f"  phase 2 (the update)           {update:8.3f}  (spread over the repeats "
        f"{result['update_spread_seconds']:.3f}: the noise of each difference below)"
    )
    for name, seconds in result["components_seconds"].items():
        print(f"    {name:<27}{seconds:8.3f}  {100 * seconds / update:5.1f}%")
    print(f"  one copy's Eq.-7 step          {result['copy_step_seconds'] * 1e6:8.1f} us")
    projection = result["projection"]
    for name, seconds in projection["seconds_per_update"].items():
        print(
            f"  {updates} updates, {name:<12} {seconds:7.3f} s/update, "
            f"{projection['minutes'][name]:6.1f} min"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
