"""The GPU check: train the default four-rooms preset with each backend, print speed and nats.

One script to run once on a machine with a GPU (``pip install -e '.[jax,torch]'`` plus JAX's
CUDA wheels, e.g. ``pip install -U 'jax[cuda12]'``):

    python benchmarks/gpu_check.py [--out /tmp/gpu-check] [--updates N] [--samples 50000]

For each backend it runs ``opeb train --env four-rooms --backend B`` (the preset's 2,000 updates
unless ``--updates``) and ``opeb eval --json``, then prints the devices the checkpoint records,
updates per second (the median of the per-update figures in ``metrics.jsonl``, and all updates
over the training time) and the nats. It first prints what each framework sees. JAX trains on
its default device (the GPU when the CUDA wheels are installed); the torch learner on its
default device too (the GPU when torch is a CUDA build and sees one; ``OPEB_TORCH_DEVICE=cpu``
keeps it on the CPU). ``--updates 3 --samples 1000`` runs the same path in a minute or two on a
CPU, to check the script itself.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROBE = {
    "jax": "import jax; print('jax', jax.__version__, jax.devices())",
    "torch": (
        "import torch; print('torch', torch.__version__, 'cuda available:', "
        "torch.cuda.is_available(), torch.cuda.device_count())"
    ),
}


def run(command: list[str], timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)


def check(backend: str, out: Path, updates: int | None, samples: int) -> dict:
    """Train and evaluate with ``backend``; the figures of its row."""
    run_dir = out / backend
    command = [sys.executable, "-m", "opeb_cli", "train", "--env", "four-rooms",
               "--backend", backend, "--out", str(run_dir)]
    if updates is not None:
        command += ["--set", f"budget.updates={updates}"]
    started = time.perf_counter()
    trained = run(command, 3600)
    wall = time.perf_counter() - started
    if trained.returncode != 0:
        return {"backend": backend, "error": (trained.stderr or trained.stdout)[-1500:]}
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    speeds = [row["updates_per_second"] for row in rows if row.get("updates_per_second")]
    evaluated = run([sys.executable, "-m", "opeb_cli", "eval", str(run_dir), "--json",
                     "--samples", str(samples)], 3600)
    if evaluated.returncode != 0:
        return {"backend": backend, "error": (evaluated.stderr or evaluated.stdout)[-1500:]}
    report = json.loads(evaluated.stdout.strip().splitlines()[-1])
    last = rows[-1]
    return {
        "backend": backend,
        "devices": report["devices"],
        "updates": last["updates"],
        "train_seconds": round(last["train_seconds"], 1),
        "wall_seconds": round(wall, 1),
        "updates_per_second_median": round(statistics.median(speeds), 2),
        "updates_per_second_overall": round(last["updates"] / last["train_seconds"], 2),
        "nats": round(report["nats"], 3),
        "stderr": round(report["stderr"], 3),
        "samples": report["samples"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/opeb-gpu-check"))
    parser.add_argument("--updates", type=int, default=None)
    parser.add_argument("--samples", type=int, default=50000)
    parser.add_argument("--backends", default="jax,torch")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    backends = args.backends.split(",")
    for backend in backends:
        probe = run([sys.executable, "-c", PROBE[backend]], 300)
        print((probe.stdout or probe.stderr).strip().splitlines()[-1], flush=True)
    for backend in backends:
        print(json.dumps(check(backend, args.out, args.updates, args.samples)), flush=True)


if __name__ == "__main__":
    main()
