"""Copy-updates per second of the per-parameter estimator on 1, 2 and 4 devices, both backends.

A copy-update is one parameter-specific copy taken through one whole update (its inner steps
and its inner critic); the figure is ``copies x updates / second``, each update timed whole
(interaction phase included) after a first, compiling update. JAX: one process per device
count, with ``JAX_NUM_CPU_DEVICES=N`` CPU devices (on a GPU machine, the visible GPUs; pass
``--jax-devices`` no larger than their number). torch: ``torchrun --standalone
--nproc_per_node=N``, one thread per rank.

    python benchmarks/devices.py [--preset four-rooms-per-parameter] [--updates 3]
        [--devices 1,2,4] [--backends jax,torch] [--set KEY=VALUE ...]

On a CPU, N simulated devices or N ranks share the machine's cores: the figure then shows
what the splitting costs or saves on those cores, not what N real accelerators would give.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# This folder's backends.py would shadow the backends package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]
sys.path.insert(0, str(REPO))


def worker(backend: str, preset: str, sets: list[str], updates: int) -> None:
    """Time ``updates`` updates after a first one; process 0 prints one JSON line."""
    from opeb_cli import distributed
    from opeb_cli.resolve import resolve_config

    config = resolve_config(None, preset, None, sets, None, backend)
    processes = distributed.resolve(backend)
    distributed.start(backend, processes)
    if backend == "jax":
        from backends.jax.learner import Learner
    else:
        from backends.torch.learner import Learner
    learner = Learner(config)
    started = time.perf_counter()
    learner.step()
    first = time.perf_counter() - started
    seconds = []
    for _ in range(updates):
        started = time.perf_counter()
        learner.step()
        seconds.append(time.perf_counter() - started)
    if processes.main:
        copies = learner.n_theta + 1
        median = statistics.median(seconds)
        print(json.dumps({
            "backend": backend,
            "devices": learner.counters["devices"],
            "copies": copies,
            "first_update_s": round(first, 3),
            "update_s_median": round(median, 4),
            "update_s_all": [round(value, 4) for value in seconds],
            "copy_updates_per_second": round(copies / median, 1),
        }), flush=True)


def launch(backend: str, devices: int, args: argparse.Namespace) -> dict:
    """One worker run on ``devices`` devices (JAX) or ranks (torch); its JSON line."""
    tail = ["--worker", backend, "--preset", args.preset, "--updates", str(args.updates)]
    for item in args.set or []:
        tail += ["--set", item]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    script = str(Path(__file__).resolve())
    if backend == "jax":
        env.setdefault("JAX_PLATFORMS", "")
        env["JAX_NUM_CPU_DEVICES"] = str(devices)
        command = [sys.executable, script, *tail]
    else:
        torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
        command = [torchrun or "torchrun", "--standalone", f"--nproc_per_node={devices}",
                   script, *tail]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=3600)
    if done.returncode != 0:
        raise SystemExit(f"{backend} on {devices}: failed\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="four-rooms-per-parameter")
    parser.add_argument("--updates", type=int, default=3)
    parser.add_argument("--devices", default="1,2,4")
    parser.add_argument("--backends", default="jax,torch")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE")
    parser.add_argument("--worker", choices=["jax", "torch"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.preset, args.set or [], args.updates)
        return
    print(f"load average before: {os.getloadavg()[0]:.1f}")
    rows = []
    for backend in args.backends.split(","):
        for devices in (int(text) for text in args.devices.split(",")):
            row = launch(backend, devices, args)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    print("| backend | devices | copies | update (s, median) | copy-updates / s |")
    print("| --- | --- | --- | --- | --- |")
    for row in rows:
        print(f"| {row['backend']} | {row['devices']} | {row['copies']} | "
              f"{row['update_s_median']:.3f} | {row['copy_updates_per_second']:,.0f} |")


if __name__ == "__main__":
    main()
