"""Algorithm 2: mode-estimate flooding in TDMA slots, as a pure state machine.

Robot i keeps a tuple of mode estimates, merges every tuple it hears by element-wise max
(partition < explore < cover), and broadcasts its tuple once per period T, in its own slot
``[k T + i T / n, k T + (i + 1) T / n)`` measured by its own clock, at ``offset`` (a fraction of the
slot, default its middle) into it: the rest of the slot is guard time against clock skew.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace


class Mode(enum.IntEnum):
    PARTITION = 0
    EXPLORE = 1
    COVER = 2


@dataclass(frozen=True)
class FloodState:
    robot: int
    n: int
    period: float
    modes: tuple[int, ...]
    last_period: int = -1  # the period index of our latest broadcast
    offset: float = 0.5  # where in our slot we broadcast, as a fraction of the slot

    @property
    def slot_length(self) -> float:
        return self.period / self.n

    @property
    def own(self) -> Mode:
        return Mode(self.modes[self.robot])

    def all_at_least(self, mode: Mode) -> bool:
        return min(self.modes) >= mode


def initial_flood(robot: int, n: int, period: float, mode: Mode = Mode.PARTITION, *, offset: float = 0.5) -> FloodState:
    return FloodState(robot=robot, n=n, period=period, modes=(int(mode),) * n, offset=offset)


def merge(state: FloodState, heard: tuple[int, ...]) -> FloodState:
    """Element-wise max with a received tuple."""
    merged = tuple(max(a, b) for a, b in zip(state.modes, heard))
    return state if merged == state.modes else replace(state, modes=merged)


def set_own_mode(state: FloodState, mode: Mode) -> FloodState:
    """Raise our own entry; modes only move forward."""
    if mode <= state.modes[state.robot]:
        return state
    modes = list(state.modes)
    modes[state.robot] = int(mode)
    return replace(state, modes=tuple(modes))


_EPS = 1e-9  # relative tolerance on slot boundaries: k * T computed in floating point is not exact


def slot_start(state: FloodState, period_index: int) -> float:
    return period_index * state.period + state.robot * state.slot_length


def broadcast_time(state: FloodState, period_index: int) -> float:
    return slot_start(state, period_index) + state.offset * state.slot_length


def current_period(state: FloodState, now: float) -> int:
    return math.floor(now / state.period + _EPS)


def current_slot(state: FloodState, now: float) -> int:
    """Index in [0, n) of the slot that ``now`` falls in."""
    phase = now / state.period - current_period(state, now)  # in [-eps, 1)
    return min(state.n - 1, max(0, math.floor(phase * state.n + _EPS)))


def in_own_slot(state: FloodState, now: float) -> bool:
    return current_slot(state, now) == state.robot


def _past_offset(state: FloodState, now: float) -> bool:
    start = slot_start(state, current_period(state, now))
    return now >= start + state.offset * state.slot_length - _EPS * state.period


def broadcast_due(state: FloodState, now: float) -> bool:
    """True in our slot, from its broadcast point on, of a period in which we have not yet broadcast."""
    return in_own_slot(state, now) and _past_offset(state, now) and current_period(state, now) > state.last_period


def mark_broadcast(state: FloodState, now: float) -> FloodState:
    return replace(state, last_period=current_period(state, now))


def next_broadcast_time(state: FloodState, now: float) -> float:
    """The earliest local time >= now at which a broadcast is due (``broadcast_due`` holds there)."""
    if broadcast_due(state, now):
        return now
    k = current_period(state, now)
    if k <= state.last_period or current_slot(state, now) > state.robot:
        k = max(k, state.last_period) + 1  # our slot of this period is used or over
    return max(now, broadcast_time(state, k))
