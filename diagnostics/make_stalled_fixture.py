"""Write ``tests/fixtures/four-rooms-stalled.npz``: a four-rooms state that has stalled.

Torch's initial state for training seed 3 (one of the draws that stall, ``docs/algorithm.md``,
"A folded skill map") is trained under JAX for 250 updates of the ``four-rooms`` preset with
restarts off; the reward's ``log q`` is then about 1.1 nats and the skill map is folded.

    python diagnostics/make_stalled_fixture.py tests/fixtures/four-rooms-stalled.npz
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backends.jax.learner import Learner as JaxLearner  # noqa: E402
from backends.torch.learner import Learner as TorchLearner  # noqa: E402
from opeb_cli.resolve import resolve_config  # noqa: E402

SEED, UPDATES = 3, 250


def main(out: str) -> None:
    sets = ["restart.below=null"]
    torch_start = TorchLearner(resolve_config(None, "four-rooms", None, sets, SEED, "torch"), "cpu")
    learner = JaxLearner(resolve_config(None, "four-rooms", None, sets, SEED, "jax"))
    learner.restore(dict(torch_start.arrays()), dict(torch_start.counters))
    for _ in range(UPDATES):
        metrics = learner.step()
    print(f"log q at update {UPDATES}: {metrics['log_q']:.2f}")
    np.savez_compressed(out, **learner.arrays())


if __name__ == "__main__":
    main(sys.argv[1])
