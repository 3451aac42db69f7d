"""Watching a run from the launcher: progress from the world's ground truth, the world's final status,
the recorder's outcome, and the liveness of the processes the run cannot do without.

Supervision is by liveness, not by silence: the router, the world and the recorder are looked at every
``CHECK_S`` seconds, whatever traffic flows, so a dead one is noticed within a second. Every payload the
monitor reads is decoded strictly; one that does not decode is counted and changes nothing.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from protocol import foxglove
from protocol.clock import RunClock
from protocol.errors import WireError
from protocol.keys import Keys
from protocol.log_records import RecorderSummary
from protocol.records import (
    StartMsg,
    StatusMsg,
    TruthMsg,
)
from protocol.scenario import Scenario
from protocol.transport import AsyncInbox, Envelope, Transport
from protocol.wire import Limits, decode
from world.nodes.process_faults import ProcessFaultScheduler
from world.nodes.processes import Child, ProcessGroup

log = logging.getLogger(__name__)

CHECK_S = 0.25  # how often the processes the run depends on are looked at
PROGRESS_S = 1.0
VITAL = ("router", "world", "recorder")
MODE_LETTERS = "PEC"
WARNING_LEVEL = 3


@dataclass
class Watched:
    """What the monitor saw by the time the run ended."""

    outcome: str = "not started"
    final: StatusMsg | None = None  # the world's done or failed status
    final_seq: int | None = None  # its sequence number on world/status: the log must hold it
    dead: Child | None = None  # a vital process that died first
    recorder_failure: RecorderSummary | None = None
    start: StartMsg | None = None  # the run's clock
    rejected: int = 0


class RunMonitor:
    def __init__(
        self,
        scenario: Scenario,
        keys: Keys,
        transport: Transport,
        group: ProcessGroup,
        faults: ProcessFaultScheduler,
        *,
        progress: Callable[[str], None],
        kmeans_cost: float,
        launched_at: float | None = None,
        prepared: str = "",
    ) -> None:
        self.launched_at = launched_at  # time.monotonic() of the launch, for the startup line
        self.prepared = prepared  # what of the startup went to resolving the scenario, for the same line
        self.scenario = scenario
        self.keys = keys
        self.transport = transport
        self.group = group
        self.faults = faults
        self.progress = progress
        self.kmeans_cost = kmeans_cost
        self.limits = Limits.of(scenario)
        self.watched = Watched()
        self.latest: TruthMsg | None = None
        self._said: TruthMsg | None = None  # the truth of the last progress line
        self.recorder_summary: RecorderSummary | None = None  # the recorder's last word, when it said one
        self._inbox: AsyncInbox | None = None
        self.clock_started: float | None = None  # time.monotonic() when the world said it is running

    async def watch(self, *, vital: tuple[str, ...] = VITAL) -> Watched:
        """Until the world's final status, a vital process's death, a recorder failure, or the time limit."""
        self._inbox = AsyncInbox()
        handles = [
            self.transport.subscribe(key, self._inbox.deliver)
            for key in (
                self.keys.world("status"),
                self.keys.world("truth"),
                self.keys.world("log"),
                self.keys.control("start"),
                self.keys.recorder_status,
            )
        ]
        try:
            return await self._watch(vital)
        finally:
            for h in handles:
                h.close()

    async def _watch(self, vital: tuple[str, ...]) -> Watched:
        assert self._inbox is not None
        s = self.scenario
        limit = s.network.startup_timeout + s.run.duration / s.network.speedup + 60.0
        last_print = last_sample = 0.0
        try:
            async with asyncio.timeout(limit):
                while True:
                    try:
                        async with asyncio.timeout(CHECK_S):
                            env = await self._inbox.get()
                    except TimeoutError:
                        env = None
                    now = time.monotonic()
                    if now - last_sample >= 1.0:
                        last_sample = now
                        self.group.sample()
                    if self._check_vital(vital):
                        return self.watched
                    if isinstance(env, Envelope) and self._on(env):
                        return self.watched
                    if self.latest is not None and now - last_print >= PROGRESS_S and env is not None:
                        last_print = now
                        self._say(self.latest)
        except TimeoutError:
            self.watched.outcome = f"no end after {limit:.0f} s wall"
        return self.watched

    def _check_vital(self, vital: tuple[str, ...]) -> bool:
        dead = self.group.dead(vital)
        if not dead:
            return False
        child = dead[0]
        self.watched.dead = child
        self.watched.outcome = f"the {child.name} (pid {child.pid}) exited with status {child.returncode}"
        self.progress(f"{child.name} (pid {child.pid}) exited early; its log ends:\n{child.tail()}")
        return True

    def _decode(self, kind, env: Envelope):
        try:
            return decode(kind, env.payload, self.limits)
        except WireError as exc:
            self.watched.rejected += 1
            if self.watched.rejected in (1, 100, 10_000):
                log.warning(
                    "launcher: rejected a message on %s: %s (%d so far)",
                    env.key[:200],
                    str(exc)[:200],
                    self.watched.rejected,
                )
            return None

    def _on(self, env: Envelope) -> bool:
        """Take one message; True when the run is over."""
        keys = self.keys
        if env.key == keys.control("start"):
            start = self._decode(StartMsg, env)
            if start is not None and self.watched.start is None:
                self.watched.start = start
                self.faults.start(RunClock(start.start_unix_ns, start.speedup))
        elif env.key == keys.world("truth"):
            truth = self._decode(TruthMsg, env)
            if truth is not None:
                self.latest = truth
        elif env.key == keys.world("log"):
            line = self._decode(foxglove.LogLine, env)
            if line is not None and line.level >= WARNING_LEVEL:
                self.progress(f"world: {line.message}")
        elif env.key == keys.recorder_status:
            summary = self._decode(RecorderSummary, env)
            if summary is not None:
                self.recorder_summary = summary
                if summary.status == "failed":
                    self.watched.recorder_failure = summary
                    self.watched.outcome = f"the recorder failed: {summary.error}"
                    return True
        elif env.key == keys.world("status"):
            status = self._decode(StatusMsg, env)
            if status is None:
                return False
            if status.status == "running" and self.clock_started is None:
                self.clock_started = time.monotonic()
                after = (
                    f" {self.clock_started - self.launched_at:.1f} s after the launch{self.prepared}"
                    if self.launched_at is not None
                    else ""
                )
                self.progress(f"all processes connected; the clock has started{after}")
            elif status.status in ("done", "failed"):
                self.watched.final, self.watched.final_seq = status, env.seq
                self.watched.outcome = status.reason or status.status
                if self.latest is not None and self.latest is not self._said:
                    self._say(self.latest)  # where the run ended, unless the last line said it
                return True
        return False

    def _say(self, truth: TruthMsg) -> None:
        self._said = truth
        self.progress(self.line(truth))

    def line(self, truth: TruthMsg) -> str:
        """One progress line: simulated time, robots per mode, cost against k-means, L2, spread."""
        modes = truth.modes.tolist()
        counts = " ".join(f"{MODE_LETTERS[m]}:{sum(1 for x in modes if x == m)}" for m in range(3))
        cost, kcost = truth.cost, self.kmeans_cost
        ratio = f" ({cost / kcost:.3f}x k-means)" if cost and kcost and math.isfinite(kcost) else ""
        l2 = truth.errors.l2[truth.alive]
        l2 = l2[l2 == l2]
        l2_text = f"  L2 {l2.mean():.4f}" if l2.size else ""
        spread_text = f"  spread {truth.consensus:.4f}" if truth.consensus is not None else ""
        cost_text = f"H={cost:.4e}" if cost is not None else "H=-"
        return (
            f"t={truth.t:6.2f}s  {counts}  alive {int(truth.alive.sum())}  {cost_text}{ratio}{l2_text}"
            f"{spread_text}  missed ticks {truth.missed_ticks}"
        )
