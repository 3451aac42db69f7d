"""The robot process's asyncio runtime: it moves messages and time to and from the sans-IO core.

It computes nothing of the algorithm. It subscribes to its own observations and to its current
neighbours' keys only (re-subscribing as the graph changes), drops anything else, feeds the core, and
publishes what the core returns. TDMA broadcasts are timed by the robot's own clock model.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from agents import core
from protocol.clock import ClockModel, RunClock
from protocol.errors import WireError
from protocol.faults import CollisionWindow, FaultModel
from protocol.keys import Keys
from protocol.lifecycle import on_stop_signals, parent_gone
from protocol.messages import FloodMsg, Limits, Observation, RobotStateMsg
from protocol.transport import AsyncInbox, Envelope, Handle, Transport, wall_ns

log = logging.getLogger(__name__)

KIND_KEY = {"state": "state", "flood": "flood", "command": "cmd", "event": "event"}
_STOP = object()


@dataclass(frozen=True)
class StartSignal:
    start_unix_ns: int
    speedup: float


def parse_start(payload: bytes) -> StartSignal:
    try:
        obj = json.loads(payload)
        start, speedup = obj["start_unix_ns"], obj["speedup"]
    except (ValueError, KeyError, TypeError) as exc:
        raise WireError(f"control.start: expected start_unix_ns and speedup ({exc})") from None
    if isinstance(start, bool) or not isinstance(start, int) or start <= 0:
        raise WireError(f"control.start.start_unix_ns: expected a positive integer, got {start!r}")
    if isinstance(speedup, bool) or not isinstance(speedup, (int, float)) or not 0 < speedup <= 100:
        raise WireError(f"control.start.speedup: expected a number in (0, 100], got {speedup!r}")
    return StartSignal(start_unix_ns=start, speedup=float(speedup))


class RobotAgent:
    def __init__(self, params: core.RobotParams, transport: Transport, keys: Keys, *,
                 clock_model: ClockModel = ClockModel(), wall: Callable[[], int] = wall_ns,
                 parent_pid: int | None = None, faults: FaultModel | None = None) -> None:
        self.params = params
        self.transport = transport
        self.keys = keys
        self.model = clock_model
        self.wall = wall
        self.parent_pid = parent_pid
        self.limits = Limits(n=params.n, m=params.geometry.basis.m)
        self.state = core.initial_state(params)
        self.clock: RunClock | None = None
        self.subscriptions: dict[int, list[Handle]] = {}
        self.counts: Counter = Counter()
        self._reported: Counter = Counter()
        self._inbox: AsyncInbox | None = None
        self._started = asyncio.Event()
        self._last_state: tuple[bytes, int, int] | None = None  # served to new neighbours (Zenoh thread)
        self.faults = faults if faults is not None and faults.active else None
        self.radio = CollisionWindow(faults.faults.airtime) if self.faults and faults.faults.airtime > 0 else None
        self.decisions: list[list] = []  # fault decisions not yet published
        self._fault_seq = 0

    # -- clocks

    def local_now(self) -> float:
        assert self.clock is not None
        return self.model.local(self.clock.true_now())

    def stamp_ns(self, local: float) -> int:
        assert self.clock is not None
        return self.clock.unix_ns(local)

    # -- the process

    async def run(self) -> None:
        """Until a stop message, SIGTERM/SIGINT, or the parent process's death."""
        inbox = AsyncInbox()
        self._inbox = inbox
        i = self.params.robot
        handles = [self.transport.subscribe(self.keys.observation(i), inbox.deliver),
                   self.transport.subscribe(self.keys.control("*"), inbox.deliver)]
        on_stop_signals(lambda: inbox.deliver(_STOP))
        self.transport.fetch(self.keys.control("start"), inbox.deliver)  # if the run has begun (a restart)
        for kind in KIND_KEY.values():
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
            if isinstance(item, tuple):  # a message the fault layer held back, now due
                self._hand_over(item[1])
                continue
            assert isinstance(item, Envelope)
            self._handle(item)

    async def _timer_loop(self) -> None:
        await self._started.wait()
        assert self.clock is not None
        while True:
            local = self.local_now()
            deadline = core.next_deadline(self.params, self.state, local)
            await asyncio.sleep(self.clock.wall_delay(self.model.true_at(deadline)))
            self.state, out = core.on_timer(self.params, self.state, self.local_now())
            self._publish(out)
            if not out:  # a noisy clock read "not yet": look again shortly rather than spin
                await asyncio.sleep(0.0005)

    # -- messages

    def _handle(self, env: Envelope) -> None:
        keys, i = self.keys, self.params.robot
        if env.key == keys.control("start"):
            self._on_start(env)
            return
        if env.key == keys.control("stop"):
            raise _Stopped()
        if self.clock is None:
            self._reject(env.key, "before start")
            return
        if env.key == keys.observation(i):
            try:
                obs = Observation.decode(env.payload, self.limits)
            except WireError as exc:
                self._reject(env.key, str(exc))
                return
            if obs.robot != i:
                self._reject(env.key, f"observation for robot {obs.robot}")
                return
            # the control step happens at the observation's instant, by this robot's clock
            self.state, out = core.on_observation(self.params, self.state, obs, self.model.local(obs.stamp))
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
            msg = (RobotStateMsg if kind == "state" else FloodMsg).decode(env.payload, self.limits)
        except WireError as exc:
            self._reject(env.key, str(exc))
            return
        if msg.robot != sender:
            self._reject(env.key, f"claims to be robot {msg.robot}")
            return
        if self.faults is not None and self.faults.applies_to(kind):
            self._through_faults(kind, msg)
            return
        self._hand_over(msg)

    def _hand_over(self, msg: RobotStateMsg | FloodMsg) -> None:
        if msg.robot not in self.subscriptions:  # it stopped being a neighbour while held back
            self.counts["dropped:no longer a neighbour"] += 1
            return
        self.state, verdict = core.on_message(self.params, self.state, msg)
        self.counts[f"{msg.KIND}:{verdict}"] += 1

    # -- faults at the receiver

    def _through_faults(self, kind: str, msg: RobotStateMsg | FloodMsg) -> None:
        assert self.faults is not None and self.clock is not None and self._inbox is not None
        t = self.clock.true_now()
        decision = self.faults.decide(kind, msg.robot, self.params.robot, msg.seq, t)
        self.decisions.append([t, kind, msg.robot, msg.seq, decision.reason, list(decision.delays)])
        loop = asyncio.get_running_loop()
        for delay in decision.delays:
            if self.radio is not None and kind == "flood" and t < self.faults.faults.active_until:
                loop.call_later(delay / self.clock.speedup, self._on_air, msg)
            elif delay > 0:
                loop.call_later(delay / self.clock.speedup, self._inbox.deliver, ("late", msg))
            else:
                self._hand_over(msg)

    def _on_air(self, msg: FloodMsg) -> None:
        """A broadcast reaches our radio: hold it for the airtime, then deliver it unless another collided."""
        assert self.radio is not None and self.clock is not None
        self.radio.offer(msg.robot, msg.seq, self.clock.true_now(), msg)
        asyncio.get_running_loop().call_later(self.radio.airtime / self.clock.speedup, self._release_radio)

    def _release_radio(self) -> None:
        assert self.radio is not None and self.clock is not None
        for sender, seq, msg, lost in self.radio.release(self.clock.true_now() + 1e-9):
            if lost:
                self.decisions.append([self.clock.true_now(), "flood", sender, seq, "collision", []])
            else:
                self._hand_over(msg)

    async def _publish_decisions(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            self._flush_decisions()

    def _flush_decisions(self) -> None:
        """Every fault decision goes to the log, in batches on faults/<receiver>."""
        if not self.decisions or self.clock is None:
            return
        batch, self.decisions = self.decisions, []
        payload = json.dumps({"receiver": self.params.robot, "decisions": batch}).encode()
        self.transport.publish(f"{self.keys.prefix}/faults/{self.params.robot}", payload, seq=self._fault_seq,
                               stamp_ns=self.stamp_ns(self.local_now()))
        self._fault_seq += 1

    def _on_start(self, env: Envelope) -> None:
        if self.clock is not None:
            return
        try:
            start = parse_start(env.payload)
        except WireError as exc:
            self._reject(env.key, str(exc))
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
            key = self.keys.robot(self.params.robot, KIND_KEY[msg.KIND])
            payload, stamp = msg.encode(), self.stamp_ns(msg.stamp)
            self.transport.publish(key, payload, seq=msg.seq, stamp_ns=stamp)
            if msg.KIND == "state":
                self._last_state = (payload, msg.seq, stamp)
            self.counts[f"sent:{msg.KIND}"] += 1

    def _reject(self, key: str, reason: str) -> None:
        """Count it, and tell the log the first time and then every hundredth time."""
        short = reason.split(":")[0] if ":" in reason else reason
        self.counts[f"rejected:{short}"] += 1
        self._reported[short] += 1
        n = self._reported[short]
        if n == 1 or n % 100 == 0:
            log.warning("robot %d rejected a message on %s: %s (%d so far)", self.params.robot, key, reason, n)
            if self.clock is not None:
                self.state, ev = core.event(self.params, self.state, "rejected",
                                            {"key": key, "reason": reason[:200], "count": n}, self.local_now())
                self._publish([ev])


class _Stopped(Exception):
    pass
