"""Process faults of a run (scenario ``faults.processes``): pauses (SIGSTOP, then SIGCONT) and crashes
(SIGKILL, then optionally a fresh restart) of robot processes at their true times, by the run's clock.
Each is announced on ``faults/processes`` for the log."""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable

from protocol.clock import RunClock
from protocol.keys import Keys
from protocol.records import ProcessFaultMsg
from protocol.scenario import ProcessFaultConfig
from protocol.transport import Transport, wall_ns
from protocol.wire import encode
from world.nodes.processes import ProcessGroup

Restart = Callable[[int], None]  # start robot i's process again


class ProcessFaultScheduler:
    def __init__(
        self,
        faults: tuple[ProcessFaultConfig, ...],
        group: ProcessGroup,
        transport: Transport,
        keys: Keys,
        *,
        restart: Restart,
        progress: Callable[[str], None],
    ) -> None:
        self.faults = faults
        self.group = group
        self.transport = transport
        self.keys = keys
        self.restart = restart
        self.progress = progress
        self.paused: set[str] = set()  # robots frozen now: they must be woken to hear a stop
        self._seq = 0
        self._handles: list[asyncio.TimerHandle] = []

    def start(self, clock: RunClock) -> None:
        """Schedule every fault on the running loop, by the run's clock."""
        if self._handles:
            return
        loop = asyncio.get_running_loop()

        def at(true_s: float, action: Callable[[], None]) -> None:
            self._handles.append(loop.call_later(clock.wall_delay(true_s), action))

        for f in self.faults:
            if f.kind == "pause":
                at(f.at, lambda f=f: self._act("pause", f.robot, f.at))
                at(f.at + f.duration, lambda f=f: self._act("resume", f.robot, f.at + f.duration))
            else:
                at(f.at, lambda f=f: self._act("crash", f.robot, f.at))
                if f.duration > 0:
                    at(f.at + f.duration, lambda f=f: self._act("restart", f.robot, f.at + f.duration))

    def cancel(self) -> None:
        for handle in self._handles:
            handle.cancel()

    def wake_paused(self) -> None:
        for name in self.paused:
            self.group.signal(name, signal.SIGCONT)
        self.paused.clear()

    def _act(self, kind: str, robot: int, true_s: float) -> None:
        name = f"robot{robot}"
        if kind == "restart":
            self.restart(robot)
            child = self.group.latest(name)
        else:
            sig = {"pause": signal.SIGSTOP, "resume": signal.SIGCONT, "crash": signal.SIGKILL}[kind]
            child = self.group.signal(name, sig)
            if child is not None:
                (self.paused.add if kind == "pause" else self.paused.discard)(name)
        record = ProcessFaultMsg(kind=kind, robot=robot, t=true_s, pid=child.pid if child else None)
        self.transport.publish(self.keys.faults("processes"), encode(record), seq=self._seq, stamp_ns=wall_ns())
        self._seq += 1
        self.progress(f"fault: {kind} robot {robot} at t = {true_s:.2f} s")
