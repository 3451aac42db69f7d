"""CPU steal: the share of the time this machine's CPUs wanted to run that its hypervisor gave to other
guests (psutil's system CPU times, which Linux keeps in ``/proc/stat``). On a shared virtual machine it is
a loss of capacity that no CPU-time figure shows (a stolen moment is not counted to any thread), so the
launcher says it beside the missed ticks and ``network.speedup = "auto"`` plans with the cores that are
left."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import psutil

CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100  # what psutil divides the jiffies by
MIN_JIFFIES = 20
"""Below this much busy and stolen time (in the kernel's 1/100 s ticks) between two readings the share is
not said: it would be a count of a few ticks."""
WORTH_SAYING = 0.01
"""Below this share the steal goes unnamed: in the run summary and in auto's reason (it still counts)."""
SAMPLE_JIFFIES = 100
"""How much busy and stolen time ``steal_while_busy`` works for (1 s of one core) before it says a share."""


@dataclass(frozen=True)
class CpuTimes:
    """All CPUs' time so far, in jiffies: running (user, nice, system, irq, softirq) and stolen."""

    busy: int
    steal: int


def read_cpu_times() -> CpuTimes | None:
    """This machine's CPU times now, in jiffies (psutil's seconds times the clock ticks); None where psutil
    gives no steal (not Linux, or a kernel without the column) or cannot read the counts."""
    try:
        t = psutil.cpu_times()
    except (OSError, ValueError, TypeError, AttributeError):  # no stat file, or one psutil cannot parse
        return None
    steal = getattr(t, "steal", None)
    if steal is None:
        return None
    busy = t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0)
    if min(busy, steal) < 0:
        return None
    return CpuTimes(busy=round(busy * CLOCK_TICKS), steal=round(steal * CLOCK_TICKS))


def steal_share(before: CpuTimes | None, after: CpuTimes | None) -> float | None:
    """Of the CPU time wanted between two readings, the stolen share (0 to 1); None when either reading is
    missing, the counters went backwards, or too little time passed to say."""
    if before is None or after is None:
        return None
    busy, steal = after.busy - before.busy, after.steal - before.steal
    if busy < 0 or steal < 0 or busy + steal < MIN_JIFFIES:
        return None
    return steal / (busy + steal)


def steal_while_busy(
    before: CpuTimes | None,
    work: Callable[[], object],
    *,
    jiffies: int = SAMPLE_JIFFIES,
    max_rounds: int = 60,
    read: Callable[[], CpuTimes | None] = read_cpu_times,
) -> float | None:
    """The stolen share since ``before``, calling ``work`` (a short CPU-bound task) until the window holds
    ``jiffies`` of busy and stolen time, or ``max_rounds`` times: a share of a few ticks would be noise."""
    after = read()
    for _ in range(max_rounds):
        if before is None or after is None or (after.busy - before.busy) + (after.steal - before.steal) >= jiffies:
            break
        work()
        after = read()
    return steal_share(before, after)
