"""``opeb`` with the tests' fake backend, as a script: ``python tests/fake_opeb.py train ...``.

For the tests of ``opeb train --seeds``, whose seeds train in child processes: here the JAX
backend is :class:`conftest.FakeBackend` (each update sleeps ``OPEB_TEST_STEP_SECONDS``, default
0; the seed ``OPEB_TEST_FAILING_SEED`` fails at its third update with a non-finite value), and a
multi-seed parent started from this script starts its children with it too.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

from conftest import FakeBackend  # noqa: E402

import backends  # noqa: E402
from opeb_cli import seeds  # noqa: E402
from opeb_cli.app import main  # noqa: E402

fake = FakeBackend()
delay = float(os.environ.get("OPEB_TEST_STEP_SECONDS", "0"))
failing = os.environ.get("OPEB_TEST_FAILING_SEED")


def step(hooks: object, update: int) -> None:
    time.sleep(delay)
    if failing is not None and hooks.config.seed == int(failing) and update == 3:
        raise FloatingPointError("the loss is not finite (a test's failing seed)")


fake.step = step
real = backends.get_backend
backends.get_backend = lambda name: fake if name == "jax" else real(name)
seeds.child_command = lambda: [sys.executable, str(Path(__file__).resolve())]

if __name__ == "__main__":
    sys.argv = ["opeb", *sys.argv[1:]]
    main()
