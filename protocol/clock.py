"""Clocks. Nothing reads the system time directly: a clock is injected.

A robot's clock model maps true time t to its local reading,
``local(t) = (1 + drift_ppm * 1e-6) * t + offset + sum of steps taken by t``, and back. The lockstep
runner drives it with simulated true time; processes drive it with wall time since the run's start.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockModel:
    offset: float = 0.0
    drift_ppm: float = 0.0
    steps: tuple[tuple[float, float], ...] = ()  # (true time, jump) pairs, in true-time order

    @property
    def rate(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def local(self, t: float) -> float:
        jumps = sum(jump for at, jump in self.steps if t >= at)
        return self.rate * t + self.offset + jumps

    def true_at(self, local: float) -> float:
        """The earliest true time at which the local clock reads ``local`` or more."""
        start = 0.0
        jumps = 0.0
        for at, jump in self.steps:
            # on [start, at) the clock reads rate * t + offset + jumps
            t = (local - self.offset - jumps) / self.rate
            if t < at:
                return max(t, start)
            start = at
            jumps += jump
        return max((local - self.offset - jumps) / self.rate, start)


PERFECT = ClockModel()


class RunClock:
    """True time of a run in processes: wall seconds since the run's start, times the speed-up."""

    def __init__(self, start_unix_ns: int, speedup: float, *,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.start_unix_ns = start_unix_ns
        self.speedup = speedup
        self._wall_ns = wall_ns

    def true_now(self) -> float:
        return (self._wall_ns() - self.start_unix_ns) * 1e-9 * self.speedup

    def wall_delay(self, true_time: float) -> float:
        """Wall seconds from now until true time ``true_time`` (never negative)."""
        return max(0.0, (true_time - self.true_now()) / self.speedup)
