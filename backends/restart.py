"""Restarting a stalled OPEB learner (``restart.*``), the same way for every backend.

Some draws of the initial state stall on four-rooms (``docs/algorithm.md``, "A folded skill
map"): the skill map folds, two regions of the skill cube end on the same states, the latent
channel collapses and the reward's ``log q`` stays near 1 nat for the rest of the run, where a
learning run is above 3.4 after 250 updates. A fresh draw then learns. So ``restart.after``
updates after its start (or its last restart) a run whose ``log q`` is below ``restart.below``
draws its policy, skill side, reward functions and all their optimiser states afresh, from a
seed derived from its own and the restart's number (:func:`restart_seed`), at most
``restart.max`` times. What it has measured stays: the replay buffer (unless
``restart.keep_replay`` is false: on four-rooms-pick-place a kept buffer of one-sided grips made
the fresh draws lock too), the observation statistics, the random state and the counters (every
skill executed still counts, and the run still ends at its update budget).

The check reads ``restart.metric``: the reward's ``log q`` of that update (``four-rooms``), or
the nats of the quick evaluation made at that update (``quick_nats``; four-rooms-pick-place,
whose stalled seeds have an ordinary ``log q``), or the side of the skill cube that the outer
bandit has learnt (``skill_side``; qr-pick-place, whose short seed's cube shrank early). A
check on the quick nats by another fit than the quick checks' (``restart.fit``) makes its own
evaluation at that update (:func:`own_evaluation_fit`). The
decision and two counters kept in the checkpoint (``restarts``, ``restarted_at``) make a resumed
run restart exactly where an uninterrupted one would; in a run of several processes process 0
decides for all.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from opeb_cli.checkpoint import RNG_KEY
from opeb_cli.config import Config

KEPT_PREFIXES = ("replay.", "reward.obs_mean", "reward.obs_std")  # what a restart keeps
RESTART_COUNTERS = (("restarts", int), ("restarted_at", int))
OWN_EVALUATION = "restart_quick_nats"  # the metrics key of a check's own quick evaluation
METRIC_NAMES = {  # restart.metric: its name in a restart's message, and its unit
    "log_q": ("log q", " nats"),
    "quick_nats": ("quick nats", " nats"),
    "skill_side": ("skill side", ""),
}


def restart_seed(seed: int, restarts: int) -> int:
    """The seed of restart number ``restarts`` (1, 2, ...) of a run of ``seed``: 32 bits from
    NumPy's ``SeedSequence`` of both, so no two restarts and no plain seed share a stream by
    construction of the user's seeds 0, 1, 2, ..."""
    return int(np.random.SeedSequence([seed, restarts, 0x0EEB]).generate_state(1)[0])


def is_check(config: Config, counters: dict[str, Any]) -> bool:
    """Whether the update just counted in ``counters`` is a restart check: restarts on (an OPEB
    run), some left, and ``restart.after`` updates since the start or the last restart."""
    settings = config.restart
    if settings.below is None or config.algo != "opeb":
        return False
    if int(counters.get("restarts", 0)) >= settings.max:
        return False
    return counters["updates"] - int(counters.get("restarted_at", 0)) == settings.after


def own_evaluation_fit(config: Config, counters: dict[str, Any]) -> str | None:
    """The posterior fit of the quick evaluation that this update's check makes itself, or
    ``None``: the check makes one when it reads ``quick_nats`` by a fit (``restart.fit``) other
    than the quick checks' (``logging.quick_eval_fit``); the loop records it as
    :data:`OWN_EVALUATION`. So a threshold calibrated on one fit keeps it while ``quick_nats``
    reads what ``opeb eval`` reads."""
    fit = config.restart.fit
    if config.restart.metric != "quick_nats" or fit in (None, config.logging.quick_eval_fit):
        return None
    return fit if is_check(config, counters) else None


def check_evaluation(
    config: Config, counters: dict[str, Any], quick_eval: Callable[[str], dict[str, float]]
) -> dict[str, float]:
    """The check's own evaluation (``{OWN_EVALUATION: nats}``) when this update's check makes
    one (:func:`own_evaluation_fit`), by ``quick_eval(fit)`` (the hooks' quick evaluation of the
    current skillset); else, or where that evaluates nothing (a process other than 0), ``{}``."""
    fit = own_evaluation_fit(config, counters)
    if fit is None:
        return {}
    nats = quick_eval(fit).get("quick_nats")
    return {} if nats is None else {OWN_EVALUATION: nats}


def restart_reason(
    config: Config, counters: dict[str, Any], metrics: dict[str, float]
) -> str | None:
    """Why the run should restart after the update just counted in ``counters``; ``None`` when
    it should not (restarts off, none left, not the check's update, or ``restart.metric`` high
    enough in ``metrics``: that update's metrics with its quick evaluation's, if any)."""
    settings = config.restart
    if not is_check(config, counters):
        return None
    restarts = int(counters.get("restarts", 0))
    own = own_evaluation_fit(config, counters)
    value = metrics.get(OWN_EVALUATION if own is not None else settings.metric)
    if value is None or value >= settings.below:
        return None
    name, unit = METRIC_NAMES[settings.metric]
    if own is not None:
        name = f"{name} ({own} fit)"
    return (
        f"{name} {value:.2f} < restart.below {settings.below:g}{unit} at update "
        f"{counters['updates']}: policy, skill side and reward functions drawn afresh "
        f"(restart {restarts + 1} of at most {settings.max})"
    )


def restarted_arrays(
    current: dict[str, np.ndarray], fresh: dict[str, np.ndarray], keep_replay: bool = True
) -> dict[str, np.ndarray]:
    """``current`` with every array but the replay buffer (unless ``keep_replay`` is false),
    the observation statistics and the random state taken from ``fresh`` (a new learner's
    initial arrays, the same layout)."""
    kept = KEPT_PREFIXES if keep_replay else KEPT_PREFIXES[1:]
    if set(current) != set(fresh):
        missing = sorted(set(current) ^ set(fresh))[:3]
        raise ValueError(f"a restart's fresh state has another layout (differs in {missing})")
    return {
        name: value if name == RNG_KEY or name.startswith(kept) else fresh[name]
        for name, value in current.items()
    }


def count_restart(counters: dict[str, Any]) -> None:
    """Record in ``counters`` that the run restarted after its current update."""
    counters["restarts"] = int(counters.get("restarts", 0)) + 1
    counters["restarted_at"] = int(counters["updates"])


def restart_state(
    current: dict[str, np.ndarray],
    counters: dict[str, Any],
    seed: int,
    fresh_arrays: Callable[[int], dict[str, np.ndarray]],
    keep_replay: bool,
) -> dict[str, np.ndarray]:
    """The arrays a run of ``seed`` continues from after its next restart: a fresh draw from
    :func:`restart_seed` (``fresh_arrays(seed)``), what was measured kept
    (:func:`restarted_arrays`); the restart is counted in ``counters``."""
    fresh = fresh_arrays(restart_seed(seed, int(counters.get("restarts", 0)) + 1))
    arrays = restarted_arrays(current, fresh, keep_replay)
    count_restart(counters)
    return arrays
