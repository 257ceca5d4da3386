"""diagnostics/estimate_health.py summarises a run's logged estimate by update range."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_script


def _module():
    return load_script("diagnostics/estimate_health.py")


def test_it_averages_each_range_and_reads_the_last_updates_kl(tmp_path: Path) -> None:
    rows = [
        {
            "updates": u,
            "gradient_cosine_vs_pathwise": 1.0 if u <= 100 else (0.5 if u <= 200 else -0.5),
            "critic_slope_snr_median": 4.0 if u <= 100 else 2.0,
            "kl_replay": float(u) / 100,
            "skill_side": 1.25,
        }
        for u in range(10, 260, 10)
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = _module().health(_module().read_records(tmp_path))
    assert summary["updates"] == 250
    assert summary["cosine"] == pytest.approx([1.0, 0.5, -0.5])
    # 10 of 25 rows by update 100 read 4, the rest 2: the run's median is 2
    assert summary["snr"] == pytest.approx([4.0, 2.0])
    assert summary["kl_replay_last"] == pytest.approx([2.0, 2.5])  # updates 200 to 250
    assert summary["skill_side"] == 1.25


def test_a_paper_run_is_read_by_its_own_cosine(tmp_path: Path) -> None:
    rows = [{"updates": 10, "gradient_cosine_vs_copies": 0.3}]
    (tmp_path / "metrics.jsonl").write_text(json.dumps(rows[0]) + "\n")
    summary = _module().health(_module().read_records(tmp_path))
    assert summary["cosine"][0] == pytest.approx(0.3)
    assert summary["cosine"][1:] == [None, None] and summary["kl_replay_last"] is None
