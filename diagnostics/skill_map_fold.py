"""How much of a skillset's skill map folds: the share of the skill cube whose map to the final
ground-truth state has the minority orientation (sign of the Jacobian determinant).

A skill map that folds sends two regions of the skill cube to the same states, which no
posterior can tell apart; on four-rooms the runs that stall keep such a fold for good
(``docs/algorithm.md``, "A folded skill map"). The map is read without noise, on a grid of
normalised skills, from checkpoints (read by the project's safe loader; nothing in them runs).

    python diagnostics/skill_map_fold.py RUN/run.ckpt [RUN2/run.ckpt ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opeb_cli.checkpoint import load_checkpoint  # noqa: E402
from opeb_cli.skillset import Skillset  # noqa: E402

GRID = 81


def zero_noise(env, batch: int) -> dict[str, np.ndarray]:
    """The environment's declared noise, all zeros (room 0, no jitter)."""
    return {
        name: np.zeros((batch, *spec.shape), np.int64 if spec.kind == "integers" else np.float64)
        for name, spec in env.noise.items()
    }


def fold_share(skillset: Skillset, grid: int = GRID) -> dict[str, float]:
    """The folded share, the share on a wall (|offset| at 0.399 or more) and the spread of the
    final states of a ``grid x grid`` of skills over the cube (2-d skills only)."""
    if skillset.env.skill_dim != 2:
        raise ValueError(f"{skillset.env.name} has {skillset.env.skill_dim}-d skills, not 2")
    line = np.linspace(-0.5, 0.5, grid)
    u = np.stack(np.meshgrid(line, line, indexing="ij"), -1).reshape(-1, 2)
    actions = np.asarray(skillset.actions(float(skillset.side) * u), np.float64)
    _, truth = skillset.env.execute(actions, zero_noise(skillset.env, len(u)))
    final = np.asarray(truth, np.float64)[:, :2].reshape(grid, grid, 2)
    dx = final[1:, :-1] - final[:-1, :-1]
    dy = final[:-1, 1:] - final[:-1, :-1]
    det = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    positive, negative = float(np.mean(det > 1e-12)), float(np.mean(det < -1e-12))
    flat = final.reshape(-1, 2)
    return {
        "side": float(skillset.side),
        "folded": min(positive, negative),
        "wall": float(np.mean(np.any(np.abs(flat) >= 0.399, axis=1))),
        "std_x": float(flat[:, 0].std()),
        "std_y": float(flat[:, 1].std()),
    }


def main(paths: list[str]) -> None:
    for path in paths:
        measured = fold_share(Skillset.from_checkpoint(load_checkpoint(Path(path))))
        print(path, "  ".join(f"{key} {value:.3f}" for key, value in measured.items()))


if __name__ == "__main__":
    main(sys.argv[1:])
