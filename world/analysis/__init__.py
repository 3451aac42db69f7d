"""Reading a recorded run: the RunLog and its tables, the checkers, the summary of ``rac inspect``, and
the figures of ``rac plot``.

The names below are imported when first used, so that a tool needing one module of this package does not
import them all (the checkers alone cost a process 0.4 s)."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CHECKS": "world.analysis.checkers",
    "Verdict": "world.analysis.checkers",
    "run_checks": "world.analysis.checkers",
    "RunLog": "world.analysis.runlog",
    "RunLogBuilder": "world.analysis.runlog",
    "read_run": "world.analysis.runlog",
    "summarize": "world.analysis.summary",
    "render": "world.analysis.summary_text",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
