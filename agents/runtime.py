"""The robot process's asyncio runtime: it moves messages and time to and from the sans-IO core.

It computes nothing of the algorithm. It subscribes to its own observations and to its current
neighbours' keys only (re-subscribing as the graph changes), decodes every payload once, strictly, at
its one entry (``_handle``), drops anything else with a counted reason, feeds the core, and publishes
what the core returns. TDMA broadcasts are timed by the robot's own clock model; the network faults of
the scenario act at this receiver through the shared fault layer, at each message's arrival time.

The process wakes for its observation (once a tick), its TDMA deadlines and control messages only.
Neighbours' states and floods wait in buffers and are taken in, in arrival order, just before the core
needs them: before each control step and each broadcast. The core keeps only the latest of each, so
this is what handling them one by one would give, for a fraction of the wake-ups. A control step takes in
only what arrived before its observation (by the router's timestamps), so a process that falls behind its
inbox does not act on news from after the instant it is stepping: a flood that came later would let it
plan a tour while the last robot to stop is, at that observation, still moving.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from array import array
from bisect import bisect_right
from collections import Counter
from collections.abc import Callable
from operator import itemgetter
from typing import Any

import numpy as np

from agents.algorithm import Algorithm, key_kind, neighbours_of
from agents.guard import StepWatch, guard
from protocol.clock import ClockModel, RunClock
from protocol.errors import WireError
from protocol.faults import FaultModel, ReceiverFaults
from protocol.keys import Keys
from protocol.lifecycle import on_stop_signals, parent_gone
from protocol.records import FaultBatch, Observation, RejectedEvent, RuntimeEvent, StartMsg, StopMsg
from protocol.transport import AsyncInbox, Buffer, Envelope, Transport, wall_ns
from protocol.wire import Limits, Record, decode, encode

log = logging.getLogger(__name__)

_STOP = object()
DECISION_BATCH_S = 0.5  # wall seconds between fault-decision batches


class RobotAgent:
    def __init__(
        self,
        algorithm: Algorithm,
        config: Any,
        robot: int,
        transport: Transport,
        keys: Keys,
        *,
        limits: Limits,
        clock_model: ClockModel | None = None,
        wall: Callable[[], int] = wall_ns,
        parent_pid: int | None = None,
        faults: FaultModel | None = None,
        step_limit_s: float | None = None,
    ) -> None:
        self.watch = StepWatch(robot, algorithm.name, step_limit_s) if step_limit_s else None
        self.algorithm = guard(algorithm, self.watch)
        self.config = config  # the algorithm's constants of this robot
        self.robot = robot
        self.records = {"state": algorithm.state} | ({"flood": algorithm.flood} if algorithm.flood else {})
        self.neighbour_kinds = tuple(self.records)  # what it reads of each neighbour, in its subscriptions' order
        self.neighbours: tuple[int, ...] = ()  # as the last observation it stepped told them
        self.transport = transport
        self.keys = keys
        self.clock_model = clock_model or ClockModel()
        self.wall = wall
        self.parent_pid = parent_pid
        self.limits = limits
        self.state = self.algorithm.initial(config, robot)
        self.clock: RunClock | None = None
        self.subscriptions: dict[int, list[Buffer]] = {}
        self.counts: Counter = Counter()
        self._reported: Counter = Counter()
        self._inbox: AsyncInbox | None = None
        self._started = asyncio.Event()
        self._last_state: tuple[bytes, int, int] | None = None  # served to new neighbours (Zenoh thread)
        self.faults = ReceiverFaults(faults, robot) if faults is not None and faults.active else None
        self._fault_seq = 0
        self._cpu_at_start = 0.0
        self._step_cpu = array("d")  # thread CPU seconds of each control step
        self._received = 0
        self._sent = 0
        self._later: list[tuple[int, int, str, Envelope]] = []  # arrived after the observation last stepped
        i = robot
        self._start_key, self._stop_key = keys.control("start"), keys.control("stop")
        self._observation_key = keys.observation(i)
        self._publish_keys = {kind: keys.robot(i, kind) for kind in ("state", "flood", "cmd", "event")}

    # -- clocks

    def local_now(self) -> float:
        assert self.clock is not None
        return self.clock_model.local(self.clock.true_now())

    def stamp_ns(self, local: float) -> int:
        assert self.clock is not None
        return self.clock.unix_ns(local)

    # -- the process

    async def run(self) -> None:
        """Until a valid stop message, SIGTERM/SIGINT, or the parent process's death."""
        inbox = AsyncInbox()
        self._inbox = inbox
        i = self.robot
        handles = [
            self.transport.subscribe(self.keys.observation(i), inbox.deliver),
            self.transport.subscribe(self.keys.control("*"), inbox.deliver),
        ]
        on_stop_signals(lambda: inbox.deliver(_STOP))
        self.transport.fetch(self._start_key, inbox.deliver)  # if the run has begun (a restart)
        for key in self._publish_keys.values():
            self.transport.advertise(key)
        handles.append(self.transport.serve(self._publish_keys["state"], lambda: self._last_state))
        handles.append(self.transport.declare_token(self.keys.alive("robot", i)))
        if self.watch is not None:
            self.watch.start()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._inbox_loop(inbox))
                tg.create_task(self._timer_loop())
                if self.parent_pid is not None:
                    tg.create_task(self._watch_parent())
                if self.faults is not None:
                    tg.create_task(self._publish_decisions())
        except* _Stopped:
            pass
        finally:
            if self.watch is not None:
                self.watch.stop()
            for subs in self.subscriptions.values():
                for h in subs:
                    h.close()
            if self._later:  # arrived after the last step: never judged
                self.counts["dropped:after the last step"] += len(self._later)
            self._flush_decisions()  # the last batch
            self._report_cost()
            for h in reversed(handles):
                h.close()
            log.info("robot %d stopped: %s", i, dict(self.counts))

    async def _watch_parent(self) -> None:
        assert self.parent_pid is not None
        await parent_gone(self.parent_pid)
        log.warning("robot %d: the launcher (pid %s) is gone; stopping", self.robot, self.parent_pid)
        raise _Stopped()

    async def _inbox_loop(self, inbox: AsyncInbox) -> None:
        while True:
            self._handle_all(await inbox.get_batch())

    def _handle_all(self, items: list[object]) -> None:
        for item in items:
            if item is _STOP:
                raise _Stopped()
            assert isinstance(item, Envelope)
            self._handle(item)

    async def _timer_loop(self) -> None:
        await self._started.wait()
        assert self.clock is not None
        while True:
            local = self.local_now()
            deadline = self.algorithm.next_deadline(self.config, self.state, local, self.robot)
            await asyncio.sleep(self.clock.wall_delay(self.clock_model.true_at(deadline)))
            # an observation that came before the broadcast is stepped first, with what came before it: the
            # buffers are drained before the inbox is looked at, so nothing later slips in between
            self._drain_neighbours()
            if self._inbox is not None:
                self._handle_all(self._inbox.take_ready())
            self._take_in_neighbours()
            self.state, out = self.algorithm.on_timer(self.config, self.state, self.local_now(), self.robot)
            self._publish(out)
            if not out:  # a noisy clock read "not yet": look again shortly rather than spin
                await asyncio.sleep(0.0005)

    # -- messages: the one place this process reads untrusted bytes

    def _handle(self, env: Envelope) -> None:
        """An item of the inbox: a control message, this robot's observation, or a fetched neighbour state."""
        i = self.robot
        self._received += 1
        if env.key == self._start_key:
            self._on_start(env)
            return
        if env.key == self._stop_key:
            try:
                stop = decode(StopMsg, env.payload, self.limits)
            except WireError as exc:
                self._reject(env.key, str(exc))
                return
            log.info("robot %d: stop (%s)", i, stop.reason)
            raise _Stopped()
        if self.clock is None:
            self._reject(env.key, "before start")
            return
        if env.key == self._observation_key:
            try:
                obs = decode(Observation, env.payload, self.limits)
            except WireError as exc:
                self._reject(env.key, str(exc))
                return
            if obs.robot != i:
                self._reject(env.key, f"observation for robot {obs.robot}")
                return
            # what came before it, by the router's stamps (unstamped, there is no order to keep: everything)
            self._take_in_neighbours(until_ns=env.routed_ns)
            # the control step happens at the observation's instant, by this robot's clock
            began = time.thread_time()
            local = self.clock_model.local(obs.stamp)
            self.state, out = self.algorithm.on_observation(self.config, self.state, obs, local)
            self._step_cpu.append(time.thread_time() - began)
            self.neighbours = neighbours_of(obs)
            self._publish(out)
            self._follow_neighbours()
            return
        parsed = self.keys.parse_robot(env.key)
        if parsed is None or parsed[1] not in self.records:
            self._reject(env.key, "not a key this robot reads")
            return
        self._hand_over(self._from_neighbour(*parsed, env))

    def _from_neighbour(self, sender: int, kind: str, env: Envelope) -> list[Record]:
        """A neighbour's state or flood message (``env``, on that sender's ``kind`` key), decoded and checked,
        and what the fault layer lets through of it now."""
        if sender not in self.subscriptions:  # the late answer to a fetch from a neighbour since dropped
            self.counts["dropped:no longer a neighbour"] += 1
            return []
        try:
            msg = decode(self.records[kind], env.payload, self.limits)
        except WireError as exc:
            self._reject(env.key, str(exc))
            return []
        if msg.robot != sender:
            self._reject(env.key, f"claims to be robot {msg.robot}")
            return []
        if self.faults is not None and self.faults.applies_to(kind):
            assert self.clock is not None
            t = min(self.clock.true_at_unix(env.arrived_ns), self.clock.true_now())
            return list(self.faults.receive(kind, msg, t))  # held copies wait for _take_in_neighbours
        return [msg]

    def _drain_neighbours(self) -> None:
        """Every buffered neighbour message, into ``_later`` in arrival order.

        A buffer holds one sender's messages of one kind (its subscription is that exact key), so they
        skip the inbox's dispatch by key."""
        drained = [
            (env.arrived_ns, j, kind, env)
            for j, buffers in self.subscriptions.items()
            for kind, buffer in zip(self.neighbour_kinds, buffers)
            for env in buffer.drain()
        ]
        if drained:
            self._received += len(drained)
            self._later = sorted(self._later + drained, key=itemgetter(0))

    def _take_in_neighbours(self, until_ns: int | None = None) -> None:
        """Every neighbour message that arrived by ``until_ns`` (all of them if None), in arrival order, then
        whatever the fault layer has due by then. Later arrivals wait for the next take-in."""
        self._drain_neighbours()
        waiting = self._later
        cut = len(waiting) if until_ns is None else bisect_right(waiting, until_ns, key=itemgetter(0))
        waiting, self._later = waiting[:cut], waiting[cut:]
        ready = [msg for _, j, kind, env in waiting for msg in self._from_neighbour(j, kind, env)]
        if self.faults is not None:
            assert self.clock is not None
            now = self.clock.true_now()
            ready.extend(self.faults.release(now if until_ns is None else min(now, self.clock.true_at_unix(until_ns))))
        self._hand_over(ready)

    def _hand_over(self, msgs: list[Record]) -> None:
        if not msgs:
            return
        current = [msg for msg in msgs if msg.robot in self.subscriptions]
        if len(current) < len(msgs):  # it stopped being a neighbour while held back
            self.counts["dropped:no longer a neighbour"] += len(msgs) - len(current)
        self.state, verdicts = self.algorithm.on_messages(self.config, self.state, current, self.robot)
        for msg, verdict in zip(current, verdicts):
            self.counts[f"{key_kind(self.algorithm, msg)}:{verdict}"] += 1

    # -- the fault layer's timing

    async def _publish_decisions(self) -> None:
        while True:
            await asyncio.sleep(DECISION_BATCH_S)
            self._flush_decisions()

    def _flush_decisions(self) -> None:
        """Every fault decision goes to the log, in batches on faults/<receiver>."""
        if self.faults is None or self.clock is None:
            return
        batch = self.faults.drain()
        if not batch:
            return
        record = FaultBatch(receiver=self.robot, decisions=tuple(batch))
        self.transport.publish(
            self.keys.faults(self.robot),
            encode(record),
            seq=self._fault_seq,
            stamp_ns=self.stamp_ns(self.local_now()),
        )
        self._fault_seq += 1

    def _report_cost(self) -> None:
        """The process's CPU before and after the clock started, and its control steps' CPU, to the log."""
        if self.clock is None:
            return
        cpu = time.process_time()
        steps = np.asarray(self._step_cpu) * 1e3
        self.state, seq = self.algorithm.event_seq(self.state, self.robot)
        peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        report = RuntimeEvent(
            robot=self.robot,
            seq=seq,
            stamp=self.local_now(),
            startup_cpu_s=self._cpu_at_start,
            run_cpu_s=cpu - self._cpu_at_start,
            steps=len(steps),
            step_cpu_s=float(steps.sum()) / 1e3,
            step_median_ms=float(np.median(steps)) if len(steps) else 0.0,
            step_p90_ms=float(np.percentile(steps, 90)) if len(steps) else 0.0,
            received=self._received,
            sent=self._sent,
            peak_rss_mb=peak_kb / 1024,
        )
        self._publish([report])
        log.info(
            "robot %d: %.2f CPU s in the run (%.2f before it), %d steps of median %.3f ms CPU",
            self.robot,
            report.run_cpu_s,
            report.startup_cpu_s,
            report.steps,
            report.step_median_ms,
        )

    def _on_start(self, env: Envelope) -> None:
        try:
            start = decode(StartMsg, env.payload, self.limits)
        except WireError as exc:
            self._reject(env.key, str(exc))
            return
        if self.clock is not None:  # the run's clock is set once
            self.counts["start:repeated"] += 1
            return
        self.clock = RunClock(start.start_unix_ns, start.speedup, wall_ns=self.wall)
        self._cpu_at_start = time.process_time()
        self._started.set()
        log.info("robot %d: run starts at %d (speed-up %g)", self.robot, start.start_unix_ns, start.speedup)

    def _follow_neighbours(self) -> None:
        """Subscribe to exactly the current neighbours' state and flood keys; ask a new neighbour for its
        latest state, which it may have published just before our subscription took effect."""
        want = set(self.neighbours)
        for j in list(self.subscriptions):
            if j not in want:
                for h in self.subscriptions.pop(j):
                    h.close()
        assert self._inbox is not None
        for j in sorted(want - set(self.subscriptions)):
            self.subscriptions[j] = [
                self.transport.subscribe_buffered(self.keys.robot(j, kind), capacity=1024)
                for kind in self.neighbour_kinds
            ]
            self.transport.fetch(self.keys.robot(j, "state"), self._inbox.deliver)

    def _publish(self, out: list[Record]) -> None:
        for msg in out:
            kind = key_kind(self.algorithm, msg)
            payload, stamp = encode(msg), self.stamp_ns(msg.stamp)
            self.transport.publish(self._publish_keys[kind], payload, seq=msg.seq, stamp_ns=stamp)
            if kind == "state":
                self._last_state = (payload, msg.seq, stamp)
            self.counts[f"sent:{kind}"] += 1
            self._sent += 1

    def _reject(self, key: str, reason: str) -> None:
        """Count it, and tell the log the first time and then every hundredth time."""
        short = reason.split(":")[0] if ":" in reason else reason
        self.counts[f"rejected:{short}"] += 1
        self._reported[short] += 1
        n = self._reported[short]
        if n == 1 or n % 100 == 0:
            log.warning("robot %d rejected a message on %s: %s (%d so far)", self.robot, key[:200], reason[:300], n)
            if self.clock is not None:
                self.state, seq = self.algorithm.event_seq(self.state, self.robot)
                now = self.local_now()
                self._publish(
                    [RejectedEvent(robot=self.robot, seq=seq, stamp=now, key=key[:400], reason=reason[:400], count=n)]
                )


class _Stopped(Exception):
    pass
