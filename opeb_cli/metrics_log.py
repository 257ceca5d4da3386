"""Reading a run's ``metrics.jsonl``: one JSON object per logged update, plain data only.

A line that is not a JSON object (a partial last line of a killed run, a stray edit) is
skipped, so every reader of a run's log (``opeb viz curves``, ``opeb report``, the diagnostics)
sees the same records. Nothing in the file runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

METRICS = "metrics.jsonl"


def read_records(run: Path) -> list[dict[str, Any]]:
    """The logged records of ``run`` (a run folder, or its ``metrics.jsonl``), in file order;
    an empty list when there is no log."""
    path = run / METRICS if run.is_dir() else run
    if not path.is_file():
        return []
    records = []
    for line in path.read_text("utf-8").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict):
            records.append(row)
    return records
