"""Reading a recorded run: the RunLog and its tables, the checkers, the summary of ``rac inspect``, and
the figures of ``rac plot``.

The names below are imported when first used, so that a tool needing one module of this package does not
import them all (the checkers alone cost a process 0.4 s)."""

from __future__ import annotations

from protocol.lazy_exports import lazy_exports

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
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
