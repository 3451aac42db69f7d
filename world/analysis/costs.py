"""What a multi-process run cost, from the robots' own accounts (``RuntimeEvent``, sent as each stops)."""

from __future__ import annotations

import statistics
from typing import Any

from protocol.records import RuntimeEvent
from world.analysis.runlog import RunLog


def runtime_costs(run: RunLog) -> dict[str, Any] | None:
    """Per robot process, while the clock ran: CPU per tick (all its threads), the control step's median
    CPU, and their ratio (1 would be a runtime that costs nothing); None if no robot reported."""
    events = {e.event.robot: e.event for e in run.event_records if isinstance(e.event, RuntimeEvent) and e.event.steps}
    if not events:
        return None
    reports = list(events.values())
    per_tick = statistics.fmean(r.run_cpu_s / r.steps * 1e3 for r in reports)
    step = statistics.median(r.step_median_ms for r in reports)
    return {
        "robots_reporting": len(reports),
        "robot_cpu_per_tick_ms": per_tick,
        "control_step_ms": step,
        "ratio": per_tick / step if step > 0 else None,
        "step_share": sum(r.step_cpu_s for r in reports) / max(1e-12, sum(r.run_cpu_s for r in reports)),
        "startup_cpu_s": statistics.fmean(r.startup_cpu_s for r in reports),
        "peak_rss_mb": max(r.peak_rss_mb for r in reports),
    }
