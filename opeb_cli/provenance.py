"""Where a run or an evaluation came from: versions, git commit, platform, command line, time.

:func:`provenance` returns a JSON-ready dict that ``opeb train`` writes to ``RUN/run.json`` and
into the checkpoint's meta, and ``opeb eval`` into ``eval.json``. Framework versions come from
the installed packages' metadata (:mod:`importlib.metadata`), so nothing heavy is imported just
to record them; devices are listed only for a framework this process has already imported. The
git commit is read (with a timeout) only when opeb runs from a checkout; every failure leaves the
field ``None`` instead of raising.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import opeb_cli

PACKAGES = ("numpy", "jax", "jaxlib", "torch", "optax")
GIT_TIMEOUT_S = 2.0


def package_version(name: str) -> str | None:
    """The installed version of distribution ``name``, or ``None`` when it is not installed."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """opeb's, Python's and the frameworks' versions (``None`` for one not installed)."""
    found: dict[str, str | None] = {
        "opeb": opeb_cli.__version__,
        "python": platform.python_version(),
    }
    for name in PACKAGES:
        found[name] = package_version(name)
    return found


def git_state(folder: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha, "dirty": bool}`` of the checkout holding opeb, else ``None`` values."""
    folder = folder or Path(opeb_cli.__file__).resolve().parent.parent
    state: dict[str, Any] = {"commit": None, "dirty": None}
    if not (folder / ".git").exists():
        return state
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=folder, capture_output=True, text=True,
            timeout=GIT_TIMEOUT_S, check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=folder,
            capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return state
    return {"commit": commit or None, "dirty": bool(status.strip())}


def devices() -> dict[str, list[str]]:
    """The devices of each framework this process has already imported (none imported here)."""
    found: dict[str, list[str]] = {}
    if "jax" in sys.modules:
        try:
            found["jax"] = [str(device) for device in sys.modules["jax"].devices()]
        except Exception:  # a backend that cannot start reports no devices
            pass
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        try:
            names = ["cpu"]
            if torch.cuda.is_available():
                names += [
                    f"cuda:{index} ({torch.cuda.get_device_name(index)})"
                    for index in range(torch.cuda.device_count())
                ]
            found["torch"] = names
        except Exception:
            pass
    return found


def provenance(started: datetime | None = None) -> dict[str, Any]:
    """Everything above plus the platform, the full command line and the start time (UTC)."""
    started = started or datetime.now(UTC)
    return {
        "versions": versions(),
        "git": git_state(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "devices": devices(),
        "command": list(sys.argv),
        "started": started.astimezone(UTC).isoformat(timespec="seconds"),
    }


def version_lines() -> list[str]:
    """What ``opeb --version`` prints: one ``name version`` line per package."""
    lines = []
    for name, version in versions().items():
        lines.append(f"{name} {version if version is not None else 'not installed'}")
    git = git_state()
    if git["commit"]:
        lines.append(f"git {git['commit'][:12]}{' (dirty)' if git['dirty'] else ''}")
    return lines


def write_run_json(run_dir: Path, record: dict[str, Any], resumed: bool) -> Path:
    """Write ``run_dir/run.json``: ``record`` for a new run; a resumed run keeps the first
    start's record and appends ``record`` to its ``resumes`` list."""
    path = run_dir / "run.json"
    data: dict[str, Any] = record
    if resumed:
        try:
            data = json.loads(path.read_text("utf-8"))
            if not isinstance(data, dict):
                raise ValueError("not an object")
        except (OSError, ValueError):
            data = {"resumes": []}
        resumes = data.get("resumes")
        data["resumes"] = [*(resumes if isinstance(resumes, list) else []), record]
    path.write_text(json.dumps(data, indent=2) + "\n", "utf-8")
    return path
