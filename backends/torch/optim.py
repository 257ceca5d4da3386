"""Functional Adam and SGD over lists of tensors: ``(params, grads, state) -> (params, state)``.

The update rule is optax's (``optax.adam``: bias-corrected moments, ``eps`` outside the square
root; ``optax.sgd``), step by step, so the two backends take the same steps from the same
gradients. Pure functions, so a whole training step (forward, gradient, optimiser) compiles as
one ``torch.compile`` graph; written with ``torch._foreach_*`` ops (the ones ``torch.optim``
uses), so eager steps stay one kernel per op for all tensors. Every op is elementwise: stacked
parameter-specific copies stay independent (no norm or statistic across tensors or copies).

The state is ``(count, mu, nu)``: the number of steps taken (float32 scalar tensor) and Adam's
first and second moments (empty lists for SGD). Parameters and moments are always lists (never
tuples), so a compiled step sees the same input types at every call and compiles once. A
:class:`Schedule` gives the step size at a count, as optax evaluates its schedules at the count
before the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

AdamState = tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]

B1, B2, EPS = 0.9, 0.999, 1e-8


@dataclass(frozen=True)
class Schedule:
    """``lr`` decayed linearly to ``lr * final_fraction`` over ``total`` steps, then constant."""

    lr: float
    final_fraction: float = 1.0
    total: int = 1

    def __call__(self, count: torch.Tensor) -> torch.Tensor:
        done = torch.clamp(count / self.total, max=1.0)
        return self.lr * (1.0 + (self.final_fraction - 1.0) * done)


def init(params: list[torch.Tensor], rule: str = "adam") -> AdamState:
    """A fresh state: no steps taken, zero moments (on the parameters' device)."""
    count = torch.zeros((), device=params[0].device)
    if rule == "sgd":
        return count, [], []
    return (
        count,
        [torch.zeros_like(p) for p in params],
        [torch.zeros_like(p) for p in params],
    )


def step(
    rule: str,
    params: list[torch.Tensor],
    grads: list[torch.Tensor],
    state: AdamState,
    schedule: Schedule,
    foreach: bool = True,
    b1: float = B1,
) -> tuple[list[torch.Tensor], AdamState]:
    """One descent step of ``rule`` (``adam`` or ``sgd``) along ``grads``; ``b1`` is Adam's
    first-moment decay.

    ``foreach=False`` uses per-tensor ops (``torch.func.vmap`` has no rules for ``_foreach``).
    """
    count, mu, nu = state
    lr = schedule(count)
    grads = list(grads)
    if not foreach:
        return _step_per_tensor(rule, params, grads, state, lr, b1)
    if rule == "sgd":
        params = list(torch._foreach_sub(params, torch._foreach_mul(grads, lr)))
        return params, (count + 1, mu, nu)
    mu = list(torch._foreach_add(torch._foreach_mul(mu, b1), grads, alpha=1.0 - b1))
    nu = list(torch._foreach_addcmul(torch._foreach_mul(nu, B2), grads, grads, value=1.0 - B2))
    count = count + 1
    mu_hat = torch._foreach_div(mu, 1.0 - b1**count)
    nu_hat = torch._foreach_div(nu, 1.0 - B2**count)
    updates = torch._foreach_div(mu_hat, torch._foreach_add(torch._foreach_sqrt(nu_hat), EPS))
    return list(torch._foreach_sub(params, torch._foreach_mul(updates, lr))), (count, mu, nu)


def _step_per_tensor(rule, params, grads, state, lr, b1=B1):
    count, mu, nu = state
    if rule == "sgd":
        return [p - lr * g for p, g in zip(params, grads)], (count + 1, mu, nu)
    mu = [b1 * m + (1.0 - b1) * g for m, g in zip(mu, grads)]
    nu = [B2 * v + (1.0 - B2) * g * g for v, g in zip(nu, grads)]
    count = count + 1
    correction1, correction2 = 1.0 - b1**count, 1.0 - B2**count
    params = [
        p - lr * (m / correction1) / (torch.sqrt(v / correction2) + EPS)
        for p, m, v in zip(params, mu, nu)
    ]
    return params, (count, mu, nu)
