"""The shared loop in a run of several processes: process 0's stop decision is everyone's.

A fake learner (counters only) runs through :func:`backends.loop.run_loop` with an ``agree``
that stands in for the broadcast from process 0; the follower's hooks write nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

import presets
from backends.loop import run_loop
from opeb_cli.config import Config
from opeb_cli.training import FollowerHooks


class CountingLearner:
    n_theta = 3

    def __init__(self) -> None:
        self.counters: dict[str, Any] = {
            "updates": 0, "skills_executed": 0, "primitive_steps": 0, "train_seconds": 0.0
        }

    def step(self) -> dict[str, float]:
        self.counters["updates"] += 1
        return {"reward": 0.0}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"policy.theta": np.full(3, self.counters["updates"], np.float32)}


class Hooks:
    """Records what the loop did; wants to stop after ``stop_at`` updates (this process)."""

    def __init__(self, stop_at: int | None) -> None:
        self.stop_at, self.updates = stop_at, 0
        self.records: list[int] = []
        self.checkpoints: list[int] = []

    def record(self, metrics: dict[str, Any]) -> None:
        self.records.append(metrics["updates"])

    def checkpoint(self, arrays: dict[str, np.ndarray], counters: dict[str, Any]) -> None:
        self.checkpoints.append(counters["updates"])

    def quick_eval(self, arrays: dict[str, np.ndarray]) -> dict[str, float]:
        return {}

    def should_stop(self) -> bool:
        self.updates += 1
        return self.stop_at is not None and self.updates >= self.stop_at


def config(updates: int = 10) -> Config:
    raw = presets.load("smoke")
    raw["budget"] = {"updates": updates}
    raw["logging"] = {"log_every": 1, "checkpoint_every": 4, "quick_eval_every": 1000}
    return Config.model_validate(raw)


def test_a_process_stops_when_process_0_says_so_not_when_it_wants_to() -> None:
    wants_early = Hooks(stop_at=2)
    counters = run_loop(CountingLearner(), config(), wants_early, False, agree=lambda stop: False)
    assert counters["updates"] == 10
    decided = [False, False, False, False, False, True]

    def process_0(stop: bool) -> bool:
        return decided.pop(0)

    hooks = Hooks(stop_at=None)
    counters = run_loop(CountingLearner(), config(), hooks, False, agree=process_0)
    assert counters["updates"] == 6
    assert hooks.records == [1, 2, 3, 4, 5, 6]
    assert hooks.checkpoints == [4, 6]


def test_without_agree_a_process_follows_its_own_hooks() -> None:
    hooks = Hooks(stop_at=3)
    assert run_loop(CountingLearner(), config(), hooks, False)["updates"] == 3
    assert hooks.checkpoints == [3]


def test_a_follower_trains_and_writes_nothing(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    follower = FollowerHooks(config())
    counters = run_loop(CountingLearner(), config(), follower, False, agree=lambda stop: stop)
    assert counters["updates"] == 10
    assert list(tmp_path.iterdir()) == []
