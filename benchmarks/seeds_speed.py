"""Time ``opeb train --seeds`` as separate processes against ``--vectorise`` (one seed axis).

    python benchmarks/seeds_speed.py          # four-rooms, 2 and 4 seeds, 100 updates each
    python benchmarks/seeds_speed.py --counts 2 4 --updates 200 --json speed.json

For each seed count S it runs the real command twice, one after the other on the same machine:
``opeb train --preset P --seeds 0-(S-1) --set budget.updates=U`` (one process per seed, at most
one per CPU core at a time) and the same with ``--vectorise`` (one process, every step vmapped
over the S seeds); the order alternates between counts, so that neither mode always runs first
under a drifting load. Quick evaluations are switched off (``logging.quick_eval_every`` above the
budget) and one checkpoint is written at the end, so the timing is training's.

Per mode it prints the command's wall seconds (startup and compilation included), the
seed-updates per second that gives (``S * U / wall``), and the steady per-seed updates per second
while training (from each seed's ``metrics.jsonl``: updates over ``train_seconds`` between its
first and last record, the median over seeds) and the CPU seconds the command's processes used
per seed-update (less sensitive to other load than wall time: on a shared machine the wall time
depends on how the scheduler shares the cores); then the ratios of the separate processes' wall
and CPU time over the vectorised ones (above 1: the vectorised run is faster). ``--json FILE``
also writes the rows. Not a test: minutes. The numbers depend on what else the machine runs: say so.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def steady_rate(folder: Path) -> float | None:
    """A seed's updates per second between its first and last record (compilation left out)."""
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").open()]
    if len(rows) < 2:
        return None
    first, last = rows[0], rows[-1]
    seconds = last["train_seconds"] - first["train_seconds"]
    return (last["updates"] - first["updates"]) / seconds if seconds > 0 else None


def _children_cpu() -> float:
    """User and system CPU seconds of every finished child process (and theirs) so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_mode(preset: str, count: int, updates: int, vectorise: bool, root: Path) -> dict[str, Any]:
    """One ``opeb train --seeds`` command, timed; its row."""
    mode = "vectorised" if vectorise else "processes"
    out = root / f"{mode}-{count}"
    command = [
        sys.executable, "-m", "opeb_cli", "train", "--preset", preset, "--backend", "jax",
        "--seeds", f"0-{count - 1}", "--out", str(out),
        "--set", f"budget.updates={updates}", "--set", "budget.seconds=null",
        "--set", f"logging.log_every={max(1, updates // 10)}",
        "--set", f"logging.quick_eval_every={updates + 1}",
        "--set", f"logging.checkpoint_every={updates}",
    ]  # fmt: skip
    command += ["--vectorise"] if vectorise else []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cpu_before = _children_cpu()
    started = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True, cwd=root)
    wall = time.perf_counter() - started
    cpu = _children_cpu() - cpu_before
    if done.returncode != 0:
        raise SystemExit(f"{mode} with {count} seeds failed:\n{done.stdout}\n{done.stderr}")
    rates = [steady_rate(out / f"seed-{seed}") for seed in range(count)]
    known = [rate for rate in rates if rate is not None]
    return {
        "mode": mode,
        "seeds": count,
        "updates": updates,
        "wall_seconds": wall,
        "seed_updates_per_second": count * updates / wall,
        "cpu_seconds": cpu,
        "cpu_seconds_per_seed_update": cpu / (count * updates),
        "steady_updates_per_second_per_seed": statistics.median(known) if known else None,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="four-rooms")
    parser.add_argument("--counts", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    print(f"{args.preset}, {args.updates} updates per seed, {os.cpu_count()} CPU cores; load "
          f"average {os.getloadavg()[0]:.2f} at the start", flush=True)  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory(prefix="opeb-seeds-speed-") as folder:
        for index, count in enumerate(args.counts):
            order = (False, True) if index % 2 == 0 else (True, False)
            pair = {}
            for vectorise in order:
                row = run_mode(args.preset, count, args.updates, vectorise, Path(folder))
                row["load_average"] = os.getloadavg()[0]
                pair[row["mode"]] = row
                rows.append(row)
                steady = row["steady_updates_per_second_per_seed"]
                print(f"{count} seeds, {row['mode']:>10}: {row['wall_seconds']:7.1f} s wall, "
                      f"{row['seed_updates_per_second']:6.2f} seed-updates/s, steady "
                      f"{steady if steady is None else round(steady, 2)} updates/s per seed, "
                      f"{row['cpu_seconds_per_seed_update']:.3f} CPU s per seed-update "
                      f"(load {row['load_average']:.2f})", flush=True)  # fmt: skip
            processes, vectorised = pair["processes"], pair["vectorised"]
            wall = processes["wall_seconds"] / vectorised["wall_seconds"]
            cpu = processes["cpu_seconds"] / vectorised["cpu_seconds"]
            print(f"{count} seeds: processes / vectorised: wall time {wall:.2f}, CPU time "
                  f"{cpu:.2f} (above 1: vectorised is faster)", flush=True)  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n", "utf-8")


if __name__ == "__main__":
    main()
