"""The signals that stop a training cleanly: SIGINT (Ctrl-C) and SIGTERM (a scheduler).

Either one asks the run to stop after the current update and write its checkpoint; a second one
aborts at once, keeping the last checkpoint. The process then exits with the shell's code for
the signal: 130 for SIGINT, 143 for SIGTERM (what SLURM and Kubernetes send before killing).
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from typing import Any

# The reason a run records when it is stopped by each signal, and the exit code it ends with.
STOPS: dict[int, tuple[str, int]] = {
    signal.SIGINT: ("Ctrl-C", 130),
    signal.SIGTERM: ("SIGTERM", 143),
}
Handler = Callable[[int, Any], None]


def reason_of(signum: int) -> str:
    """The stop reason of signal ``signum`` (``"Ctrl-C"`` or ``"SIGTERM"``)."""
    return STOPS.get(signum, (signal.Signals(signum).name, 128 + signum))[0]


def exit_code_of(reason: str | None) -> int | None:
    """The exit code of a run stopped for ``reason``, ``None`` when no signal stopped it."""
    for name, code in STOPS.values():
        if reason == name:
            return code
    return None


def install(handler: Handler) -> dict[int, Any]:
    """Make ``handler`` handle SIGINT and SIGTERM; return the handlers it replaced."""
    return {signum: signal.signal(signum, handler) for signum in STOPS}


def restore(previous: dict[int, Any] | None) -> None:
    """Put back the handlers :func:`install` replaced (the default where there was none)."""
    for signum, handler in (previous or {}).items():
        signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
