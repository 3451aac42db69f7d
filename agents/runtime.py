"""The robot process's asyncio runtime: it moves messages and time to and from the sans-IO core.

It computes nothing of the algorithm. It subscribes to its own observations and to its current
neighbours' keys only (re-subscribing as the graph changes), decodes every payload once, strictly, at
its one entry (``_handle``), drops anything else with a counted reason, feeds the core, and publishes
what the core returns. TDMA broadcasts are timed by the robot's own clock model; the network faults of
the scenario act at this receiver through the shared fault layer.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Callable

from agents import core
from protocol.clock import ClockModel, RunClock
from protocol.errors import WireError
from protocol.faults import FaultModel, ReceiverFaults
from protocol.keys import Keys
from protocol.lifecycle import on_stop_signals, parent_gone
from protocol.records import CommandMsg, EventMsg, FaultBatch, FloodMsg, Observation, RobotStateMsg, StartMsg, StopMsg
from protocol.transport import AsyncInbox, Envelope, Handle, Transport, wall_ns
from protocol.wire import Limits, decode, encode

log = logging.getLogger(__name__)

KEY_KIND = {RobotStateMsg: "state", FloodMsg: "flood", CommandMsg: "cmd"}  # events: "event"
_STOP = object()
_RELEASE = object()  # the fault layer holds messages due now
DECISION_BATCH_S = 0.5  # wall seconds between fault-decision batches


def _key_kind(msg: core.Outgoing) -> str:
    """The last chunk of the key a robot publishes ``msg`` on."""
    return "event" if isinstance(msg, EventMsg) else KEY_KIND[type(msg)]


class RobotAgent:
    def __init__(self, params: core.RobotParams, transport: Transport, keys: Keys, *, limits: Limits,
                 clock_model: ClockModel | None = None, wall: Callable[[], int] = wall_ns,
                 parent_pid: int | None = None, faults: FaultModel | None = None) -> None:
        self.params = params
        self.transport = transport
        self.keys = keys
        self.clock_model = clock_model or ClockModel()
        self.wall = wall
        self.parent_pid = parent_pid
        self.limits = limits
        self.state = core.initial_state(params)
        self.clock: RunClock | None = None
        self.subscriptions: dict[int, list[Handle]] = {}
        self.counts: Counter = Counter()
        self._reported: Counter = Counter()
        self._inbox: AsyncInbox | None = None
        self._started = asyncio.Event()
        self._last_state: tuple[bytes, int, int] | None = None  # served to new neighbours (Zenoh thread)
        self.faults = ReceiverFaults(faults, params.robot) if faults is not None and faults.active else None
        self._release_timer: asyncio.TimerHandle | None = None
        self._fault_seq = 0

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
        i = self.params.robot
        handles = [self.transport.subscribe(self.keys.observation(i), inbox.deliver),
                   self.transport.subscribe(self.keys.control("*"), inbox.deliver)]
        on_stop_signals(lambda: inbox.deliver(_STOP))
        self.transport.fetch(self.keys.control("start"), inbox.deliver)  # if the run has begun (a restart)
        for kind in ("state", "flood", "cmd", "event"):
            self.transport.advertise(self.keys.robot(i, kind))
        handles.append(self.transport.serve(self.keys.robot(i, "state"), lambda: self._last_state))
        handles.append(self.transport.declare_token(self.keys.alive("robot", i)))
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
            if self._release_timer is not None:
                self._release_timer.cancel()
            for subs in self.subscriptions.values():
                for h in subs:
                    h.close()
            self._flush_decisions()  # the last batch
            for h in reversed(handles):
                h.close()
            log.info("robot %d stopped: %s", i, dict(self.counts))

    async def _watch_parent(self) -> None:
        assert self.parent_pid is not None
        await parent_gone(self.parent_pid)
        log.warning("robot %d: the launcher (pid %s) is gone; stopping", self.params.robot, self.parent_pid)
        raise _Stopped()

    async def _inbox_loop(self, inbox: AsyncInbox) -> None:
        while True:
            item = await inbox.get()
            if item is _STOP:
                raise _Stopped()
            if item is _RELEASE:
                self._release_due()
                continue
            assert isinstance(item, Envelope)
            self._handle(item)

    async def _timer_loop(self) -> None:
        await self._started.wait()
        assert self.clock is not None
        while True:
            local = self.local_now()
            deadline = core.next_deadline(self.params, self.state, local)
            await asyncio.sleep(self.clock.wall_delay(self.clock_model.true_at(deadline)))
            self.state, out = core.on_timer(self.params, self.state, self.local_now())
            self._publish(out)
            if not out:  # a noisy clock read "not yet": look again shortly rather than spin
                await asyncio.sleep(0.0005)

    # -- messages: the one place this process reads untrusted bytes

    def _handle(self, env: Envelope) -> None:
        keys, i = self.keys, self.params.robot
        if env.key == keys.control("start"):
            self._on_start(env)
            return
        if env.key == keys.control("stop"):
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
        if env.key == keys.observation(i):
            try:
                obs = decode(Observation, env.payload, self.limits)
            except WireError as exc:
                self._reject(env.key, str(exc))
                return
            if obs.robot != i:
                self._reject(env.key, f"observation for robot {obs.robot}")
                return
            # the control step happens at the observation's instant, by this robot's clock
            self.state, out = core.on_observation(self.params, self.state, obs, self.clock_model.local(obs.stamp))
            self._publish(out)
            self._follow_neighbours()
            return
        parsed = keys.parse_robot(env.key)
        if parsed is None or parsed[1] not in ("state", "flood"):
            self._reject(env.key, "not a key this robot reads")
            return
        sender, kind = parsed
        if sender not in self.subscriptions:  # a sample can arrive just after undeclare
            self._reject(env.key, "not a neighbour")
            return
        try:
            msg = decode(RobotStateMsg if kind == "state" else FloodMsg, env.payload, self.limits)
        except WireError as exc:
            self._reject(env.key, str(exc))
            return
        if msg.robot != sender:
            self._reject(env.key, f"claims to be robot {msg.robot}")
            return
        if self.faults is not None and self.faults.applies_to(kind):
            assert self.clock is not None
            t = self.clock.true_now()
            for now in self.faults.receive(kind, msg, t):
                self._hand_over(now)
            self._arm_release()
            return
        self._hand_over(msg)

    def _hand_over(self, msg: RobotStateMsg | FloodMsg) -> None:
        if msg.robot not in self.subscriptions:  # it stopped being a neighbour while held back
            self.counts["dropped:no longer a neighbour"] += 1
            return
        self.state, verdict = core.on_message(self.params, self.state, msg)
        self.counts[f"{'state' if isinstance(msg, RobotStateMsg) else 'flood'}:{verdict}"] += 1

    # -- the fault layer's timing

    def _arm_release(self) -> None:
        """Wake the inbox when the fault layer's next held message is due."""
        assert self.faults is not None and self.clock is not None and self._inbox is not None
        due = self.faults.next_due()
        if self._release_timer is not None:
            self._release_timer.cancel()
            self._release_timer = None
        if due is not None:
            inbox = self._inbox
            self._release_timer = asyncio.get_running_loop().call_later(
                self.clock.wall_delay(due), inbox.deliver, _RELEASE)

    def _release_due(self) -> None:
        assert self.faults is not None and self.clock is not None
        self._release_timer = None
        for msg in self.faults.release(self.clock.true_now()):
            self._hand_over(msg)
        self._arm_release()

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
        record = FaultBatch(receiver=self.params.robot, decisions=tuple(batch))
        self.transport.publish(self.keys.faults(self.params.robot), encode(record), seq=self._fault_seq,
                               stamp_ns=self.stamp_ns(self.local_now()))
        self._fault_seq += 1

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
        self._started.set()
        log.info("robot %d: run starts at %d (speed-up %g)", self.params.robot, start.start_unix_ns, start.speedup)

    def _follow_neighbours(self) -> None:
        """Subscribe to exactly the current neighbours' state and flood keys; ask a new neighbour for its
        latest state, which it may have published just before our subscription took effect."""
        want = set(self.state.neighbours)
        for j in list(self.subscriptions):
            if j not in want:
                for h in self.subscriptions.pop(j):
                    h.close()
        assert self._inbox is not None
        for j in sorted(want - set(self.subscriptions)):
            self.subscriptions[j] = [self.transport.subscribe(self.keys.robot(j, kind), self._inbox.deliver)
                                     for kind in ("state", "flood")]
            self.transport.fetch(self.keys.robot(j, "state"), self._inbox.deliver)

    def _publish(self, out: list[core.Outgoing]) -> None:
        for msg in out:
            kind = _key_kind(msg)
            payload, stamp = encode(msg), self.stamp_ns(msg.stamp)
            self.transport.publish(self.keys.robot(self.params.robot, kind), payload, seq=msg.seq, stamp_ns=stamp)
            if kind == "state":
                self._last_state = (payload, msg.seq, stamp)
            self.counts[f"sent:{kind}"] += 1

    def _reject(self, key: str, reason: str) -> None:
        """Count it, and tell the log the first time and then every hundredth time."""
        short = reason.split(":")[0] if ":" in reason else reason
        self.counts[f"rejected:{short}"] += 1
        self._reported[short] += 1
        n = self._reported[short]
        if n == 1 or n % 100 == 0:
            log.warning("robot %d rejected a message on %s: %s (%d so far)", self.params.robot, key[:200],
                        reason[:300], n)
            if self.clock is not None:
                self.state, ev = core.rejected(self.params, self.state, key=key, reason=reason, count=n,
                                               now=self.local_now())
                self._publish([ev])


class _Stopped(Exception):
    pass
