"""Where a pick-and-place skillset leaves the object: the share of skills that move it and the
spread of its final position, beside the agent's, from fresh skills of checkpoints.

A skillset can cover the room with the agent and still leave the object on a narrow arc, so two
of its four skill dimensions carry little (``docs/algorithm.md``); this reads that from the
ground truth of real rollouts (one noisy execution per skill, as ``opeb eval`` draws them).
Checkpoints are read by the project's safe loader; nothing in them runs.

    python diagnostics/object_spread.py RUN/run.ckpt [RUN2/run.ckpt ...] [--skills 5000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.evaluation import collect_samples  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

MOVED = 0.05  # an object that ends this far from its start was carried


def object_spread(skillset: Skillset, skills: int, seed: int = 0) -> dict[str, float]:
    """The skill side, the share of skills that move the object, and the std per axis of the
    agent's and the object's final positions (a pick-and-place task: truth ``(p, q)``)."""
    env = skillset.env
    if env.truth_parts != ("agent", "object"):
        raise ValueError(f"{env.name} has no object (its truth is {env.truth_parts})")
    truth = collect_samples(skillset, skills, seed=seed).truth.astype(np.float64)
    agent, obj = truth[:, :2], truth[:, 2:4]
    start = np.asarray(env.truth_s0, np.float64)[2:4]
    return {
        "side": float(skillset.side),
        "moved": float(np.mean(np.linalg.norm(obj - start, axis=1) > MOVED)),
        "agent_std_x": float(agent[:, 0].std()),
        "agent_std_y": float(agent[:, 1].std()),
        "object_std_x": float(obj[:, 0].std()),
        "object_std_y": float(obj[:, 1].std()),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--skills", type=int, default=5000)
    args = parser.parse_args(argv)
    for path in args.checkpoints:
        measured = object_spread(Skillset.from_checkpoint(load_checkpoint(path)), args.skills)
        print(path, "  ".join(f"{key} {value:.3f}" for key, value in measured.items()))


if __name__ == "__main__":
    main()
