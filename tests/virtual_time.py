"""An asyncio event loop on virtual time, for running the process runtimes in one process.

When nothing is ready to run, the loop's clock jumps to the next timer instead of waiting for it, so a
run takes as long as its computation, and computing never makes a deadline late: the world misses no
tick however loaded the machine is, and a run's outcome does not depend on the machine's speed. Real
readiness (the self-pipe of ``call_soon_threadsafe``, sockets) is still polled, without waiting.
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")

EPOCH_NS = 1_800_000_000 * 10**9  # the virtual wall clock's reading at loop time 0


class _JumpingSelector(selectors.DefaultSelector):
    def __init__(self, loop: VirtualTimeLoop) -> None:
        super().__init__()
        self._loop = loop

    def select(self, timeout: float | None = None) -> list:
        events = super().select(0)
        if events or timeout == 0:
            return events
        if timeout is None:  # nothing scheduled: only another thread can wake us
            return super().select(None)
        self._loop.advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    def __init__(self) -> None:
        self._virtual = 0.0
        super().__init__(_JumpingSelector(self))

    def time(self) -> float:
        return self._virtual

    def advance(self, seconds: float) -> None:
        self._virtual += seconds

    def wall_ns(self) -> int:
        """The virtual wall clock (Unix ns), for the components' injected clocks."""
        return EPOCH_NS + round(self._virtual * 1e9)


def run_virtual(make: Any) -> Any:
    """Run ``make(loop)`` (a function returning a coroutine) to completion on a fresh virtual-time loop."""
    loop = VirtualTimeLoop()
    try:
        coro: Coroutine[Any, Any, T] = make(loop)
        return loop.run_until_complete(coro)
    finally:
        loop.close()
