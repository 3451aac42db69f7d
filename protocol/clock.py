"""Clocks. Nothing reads the system time directly: a clock is injected.

A robot's clock model maps true time t to its local reading,
``local(t) = (1 + drift_ppm * 1e-6) * t + offset + sum of steps taken by t``, and back. The lockstep
runner drives it with simulated true time; processes drive it with wall time since the run's start.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protocol.scenario import ClocksConfig


@dataclass(frozen=True)
class ClockModel:
    offset: float = 0.0
    drift_ppm: float = 0.0
    steps: tuple[tuple[float, float], ...] = ()  # (true time, jump) pairs, in true-time order
    jitter: float = 0.0  # standard deviation of a reading's noise, a deterministic function of the time
    seed: int = 0

    @property
    def rate(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def base(self, t: float) -> float:
        jumps = sum(jump for at, jump in self.steps if t >= at)
        return self.rate * t + self.offset + jumps

    def local(self, t: float) -> float:
        """The clock's reading at true time t."""
        if self.jitter == 0.0:
            return self.base(t)
        from protocol.faults import unit

        k = int(round(t * 1e6))  # one noise value per microsecond of true time
        u1, u2 = unit(self.seed, "jitter", k), unit(self.seed, "jitter2", k)
        return self.base(t) + self.jitter * math.sqrt(-2.0 * math.log1p(-u1)) * math.cos(2 * math.pi * u2)

    def true_at(self, local: float) -> float:
        """The earliest true time at which the clock (without its reading noise) reads ``local`` or more."""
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


def clock_models(clocks: ClocksConfig, n: int, seed: int) -> list[ClockModel]:
    """Each robot's clock: offsets and drifts drawn from the seed, unless listed explicitly."""
    rng = np.random.default_rng([seed, 3])
    offsets = list(clocks.offsets) or rng.uniform(0.0, clocks.offset_max, n).tolist()
    drifts = list(clocks.drifts_ppm) or rng.uniform(-clocks.drift_ppm_max, clocks.drift_ppm_max, n).tolist()
    out = []
    for i in range(n):
        steps = tuple(sorted((st.at, st.jump) for st in clocks.steps if st.robot == i))
        out.append(
            ClockModel(
                offset=float(offsets[i]),
                drift_ppm=float(drifts[i]),
                steps=steps,
                jitter=clocks.jitter,
                seed=seed * 1000 + i,
            )
        )
    return out


class RunClock:
    """True time of a run in processes: wall seconds since the run's start, times the speed-up."""

    def __init__(self, start_unix_ns: int, speedup: float, *, wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.start_unix_ns = start_unix_ns
        self.speedup = speedup
        self._wall_ns = wall_ns

    def true_now(self) -> float:
        return self.true_at_unix(self._wall_ns())

    def true_at_unix(self, unix_ns: int) -> float:
        """The run's true time at wall time ``unix_ns`` (an arrival stamp)."""
        return (unix_ns - self.start_unix_ns) * 1e-9 * self.speedup

    def unix_ns(self, seconds: float) -> int:
        """A run-time reading (s since the start, by any clock) as Unix ns: the log's publish_time scale."""
        return self.start_unix_ns + int(round(seconds * 1e9))

    def wall_delay(self, true_time: float) -> float:
        """Wall seconds from now until true time ``true_time`` (never negative)."""
        return max(0.0, (true_time - self.true_now()) / self.speedup)
