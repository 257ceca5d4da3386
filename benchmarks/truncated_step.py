"""Time one step of the evaluation posterior's head phase, side by side in one process.

    python benchmarks/truncated_step.py
    python benchmarks/truncated_step.py --features 40 --batch 128 --rounds 7

The image fit's head phase (:func:`opeb_cli.posterior_fit.refine_head`) takes thousands of AdamW
steps of the MLP head alone on the frozen encoder's features, so the cost of one step decides
most of an image fit's time. This times, on random features of the head's width, one such step
(a jitted ``jax.lax.scan`` of 250 steps of the 3 x 256 ReLU MLP, Adam) under three losses:

- ``gaussian``: the plain Gaussian head's log-density;
- ``truncated``: the truncated head as :func:`backends.core.interval_log_mass` computes it, both
  bounds of each coordinate's interval through one ``log_ndtr`` call;
- ``truncated, two calls``: the same density with ``log_ndtr`` called once per bound, as before.

The three alternate round by round, so they see the same load from other processes; each
reports its median milliseconds per step, and the last line the ratio of the two truncated
ones. On a CPU, XLA runs each of ``log_ndtr``'s small kernels at a fixed cost, so the number of
calls, not the 512 values, is what a step pays for. Not a test: about a minute.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backends import core  # noqa: E402

STEPS = 250  # steps per scan: the image default's validation interval
SKILL_DIM = 4
HALF_WIDTH = 0.5


def two_call_interval_log_mass(low: Any, high: Any, log_ndtr: Callable[[Any], Any]) -> Any:
    """The interval's log mass with one ``log_ndtr`` call per bound (the reference)."""
    import jax.numpy as jnp

    mirror = low > 0
    low, high = jnp.where(mirror, -high, low), jnp.where(mirror, -low, high)
    log_high = log_ndtr(high)
    return log_high + jnp.log(-jnp.expm1(log_ndtr(low) - log_high))


def log_density(params: Any, x: Any, u: Any, loss: str) -> Any:
    """Per-sample log-density of ``u`` under the head's Gaussian, truncated or not."""
    import jax.numpy as jnp
    from jax.scipy.special import log_ndtr

    mean, log_std = core.gaussian_head(core.mlp_apply(params, x, "relu"))
    if loss == "gaussian":
        return core.gaussian_log_prob(u, mean, log_std)
    if loss == "truncated":  # the fit's own density
        return core.truncated_gaussian_log_prob(u, mean, log_std, HALF_WIDTH, log_ndtr)
    inv_std = jnp.exp(-log_std)
    low, high = (-HALF_WIDTH - mean) * inv_std, (HALF_WIDTH - mean) * inv_std
    mass = jnp.sum(two_call_interval_log_mass(low, high, log_ndtr), axis=-1)
    return core.gaussian_log_prob(u, mean, log_std) - mass


def make_run(loss: str, x: Any, u: Any) -> Callable[[Any, Any], Any]:
    """A jitted scan of Adam steps on ``loss`` over minibatches of ``x``, ``u``."""
    import jax
    import jax.numpy as jnp
    import optax

    optimizer = optax.scale_by_adam()

    def step(carry: Any, index: Any) -> tuple[Any, None]:
        params, state = carry
        grads = jax.grad(lambda p: -jnp.mean(log_density(p, x[index], u[index], loss)))(params)
        direction, state = optimizer.update(grads, state, params)
        params = jax.tree_util.tree_map(lambda p, d: p - 1e-3 * (d + 1e-4 * p), params, direction)
        return (params, state), None

    @jax.jit
    def run(params: Any, state: Any, indices: Any) -> Any:
        return jax.lax.scan(step, (params, state), indices)[0]

    return lambda params, indices: run(params, optimizer.init(params), indices)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", type=int, default=40, help="the head's input width")
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    rows = 35_000  # the training split of 50,000 skills
    x = jnp.asarray(rng.standard_normal((rows, args.features)), jnp.float32)
    u = jnp.asarray(rng.uniform(-HALF_WIDTH, HALF_WIDTH, (rows, SKILL_DIM)), jnp.float32)
    sizes = (args.features, 256, 256, 256, 2 * SKILL_DIM)
    params = [
        (jnp.asarray(rng.uniform(-0.05, 0.05, (a, b)), jnp.float32), jnp.zeros(b, jnp.float32))
        for a, b in zip(sizes[:-1], sizes[1:])
    ]
    indices = jnp.asarray(rng.integers(0, rows, (STEPS, args.batch)), jnp.int32)
    losses = ["gaussian", "truncated", "truncated, two calls"]
    runs = {loss: make_run(loss, x, u) for loss in losses}
    for run in runs.values():  # compile
        jax.block_until_ready(run(params, indices))
    times: dict[str, list[float]] = {loss: [] for loss in losses}
    for _ in range(args.rounds):
        for loss, run in runs.items():
            started = time.perf_counter()
            jax.block_until_ready(run(params, indices))
            times[loss].append((time.perf_counter() - started) / STEPS * 1e3)
    medians = {loss: statistics.median(values) for loss, values in times.items()}
    for loss in losses:
        print(f"{loss:22s} {medians[loss]:.3f} ms a step (median of {args.rounds} rounds)")
    ratio = medians["truncated, two calls"] / medians["truncated"]
    print(f"one log_ndtr call against two: {ratio:.2f}x faster a step")


if __name__ == "__main__":
    main()
