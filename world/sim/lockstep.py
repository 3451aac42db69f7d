"""The in-process lockstep runner: every robot's core and the world model in one process, in simulated
time, as a small discrete-event simulation.

Events are world ticks, message sends, releases of the fault layer and robot timers (TDMA slots by each
robot's clock), taken in (time, priority, insertion) order, so a run is bit-identical for the same
scenario. Messages reach the robots subscribed to the sender (its current Voronoi neighbours), through
the same receiver-side fault layer the Zenoh runtime uses. Every message is also handed to a log sink
as the record the processes would have sent, stamped as the recorder would stamp it (a run's true time
0 is ``LOCKSTEP_EPOCH_NS``), so the same readers and checkers serve both runtimes.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.algorithm import RobotSetup, key_kind, neighbours_of
from agents.guard import AlgorithmFailure, guard
from agents.plugins import algorithm_of, params_of
from protocol.clock import ClockModel, clock_models
from protocol.errors import WireError
from protocol.faults import FaultModel, ReceiverFaults
from protocol.lifecycle import lease_for
from protocol.recording import LOCKSTEP_EPOCH_NS, LogSink
from protocol.records import (
    CommandMsg,
    EventMsg,
    FaultBatch,
    ProcessFaultMsg,
    StartMsg,
    StatusMsg,
    TourEvent,
    TruthMsg,
    WorldSummary,
)
from protocol.scenario import Scenario
from protocol.wire import Limits, Record
from world.sim.model import WorldModel
from world.sim.resolve import resolve_scenario
from world.sim.truth import Truth

TIMER, TICK, DELIVER = 0, 1, 2  # priorities of events at the same instant


@dataclass(order=True)
class Event:
    """Something due at true time ``t``; ties go by priority, then by the order of scheduling."""

    t: float
    priority: int
    order: int
    kind: str = field(compare=False)  # timer, tick, send, release, process
    robot: int = field(compare=False, default=-1)
    payload: Any = field(compare=False, default=None)


@dataclass
class RunResult:
    scenario: Scenario  # the resolved one
    samples: list[TruthMsg]  # the ground truth every ``truth.metrics_interval``
    trajectory: np.ndarray  # (ticks + 1, n, 2) true positions at every tick
    tours: dict[int, list[int]]  # basis centre ids of each robot's (last) tour
    final_states: list[Any]  # each robot's algorithm state at the end
    final_records: dict[int, Record]  # each live robot's last state message
    end_time: float
    converged: bool
    stats: Counter = field(default_factory=Counter)

    @property
    def final(self) -> TruthMsg:
        return self.samples[-1]


class _Stamps:
    """What the recorder would have stamped: receive time and the sender's clock as Unix ns, and the
    world's own sequence numbers per key."""

    def __init__(self, sink: LogSink | None) -> None:
        self.sink = sink
        self.world_seq: Counter = Counter()

    def robot(self, topic: str, msg: Any, t: float) -> None:
        if self.sink is not None:
            self.sink.add(topic, msg, log_time=_ns(t), publish_time=_ns(msg.stamp), sequence=msg.seq)

    def world(self, topic: str, record: Any, t: float) -> None:
        if self.sink is not None:
            seq = self.world_seq[topic]
            self.world_seq[topic] += 1
            self.sink.add(topic, record, log_time=_ns(t), publish_time=_ns(t), sequence=seq)


def _ns(seconds: float) -> int:
    return LOCKSTEP_EPOCH_NS + int(round(seconds * 1e9))


class Lockstep:
    """One run of a scenario; ``run()`` goes to its time limit or to convergence."""

    def __init__(
        self,
        scenario: Scenario,
        truth: Truth,
        *,
        clocks: list[ClockModel] | None = None,
        sample_interval: float | None = None,
        sink: LogSink | None = None,
        on_tick: Callable[[WorldModel, list[Any]], None] | None = None,
        step_times: list[float] | None = None,
        step_clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.scenario = s = resolve_scenario(scenario, truth)
        self.n = n = s.robots.count
        self.dt = s.run.dt
        self.algorithm = guard(algorithm_of(s))
        self.limits = Limits.of(s)
        params = params_of(s, self.algorithm)
        known = truth.phi_grid if self.algorithm.needs_truth else None
        self.configs = [
            self.algorithm.configure(RobotSetup(i, s, truth.geometry, known_field=known), params) for i in range(n)
        ]
        self.states = [self.algorithm.initial(c, i) for i, c in enumerate(self.configs)]
        self.neighbours: list[tuple[int, ...]] = [()] * n  # each robot's, from the last observation it stepped
        self.clocks = clocks or clock_models(s.clocks, n, s.run.seed)
        self.world = WorldModel(s, truth, algorithm=self.algorithm, reader=self.configs[0])
        model = FaultModel(s.faults, s.run.seed)
        self.faults = [ReceiverFaults(model, j) for j in range(n)] if model.active else None
        self.running = [True] * n  # False while a robot's process is paused or crashed
        self.stats: Counter = Counter()
        self.samples: list[TruthMsg] = []
        self.trajectory = [self.world.positions.copy()]
        self.tours: dict[int, list[int]] = {}
        self.stamps = _Stamps(sink)
        self.on_tick = on_tick
        self.step_times = step_times
        self.step_clock = step_clock
        self._queue: list[Event] = []
        self._order = itertools.count()
        self._timer_version = [0] * n
        self.ticks = int(round(s.run.duration / self.dt))
        self.sample_every = max(1, int(round((sample_interval or s.truth.metrics_interval) / self.dt)))
        self.converged = False
        self.end_time = 0.0
        self._done = False

    # -- the event queue

    def push(self, t: float, priority: int, kind: str, robot: int = -1, payload: Any = None) -> None:
        heapq.heappush(self._queue, Event(t, priority, next(self._order), kind, robot, payload))

    def schedule_timer(self, i: int, t: float, *, after_nothing: bool = False) -> None:
        """Robot i's next TDMA broadcast, by its clock; a previous timer of i is superseded."""
        self._timer_version[i] += 1
        local = self.clocks[i].local(t)
        due = self.clocks[i].true_at(self.algorithm.next_deadline(self.configs[i], self.states[i], local, i))
        if after_nothing:  # a noisy reading said "not yet": try again a little later, never at the same t
            due = max(due, t + 1e-4)
        self.push(max(due, t), TIMER, "timer", i, self._timer_version[i])

    def run(self) -> RunResult:
        s = self.scenario
        for fault in s.faults.processes:
            self.push(fault.at, TIMER, "process", fault.robot, (fault.kind, fault.duration))
        for i in range(self.n):
            self.schedule_timer(i, 0.0)
        self.push(0.0, TICK, "tick", payload=0)
        self.stamps.world(
            "/control/start", StartMsg(start_unix_ns=LOCKSTEP_EPOCH_NS, speedup=1.0, run_id="lockstep"), 0.0
        )
        self.stamps.world("/world/status", StatusMsg(status="running", t=0.0, start_unix_ns=LOCKSTEP_EPOCH_NS), 0.0)
        handlers = {
            "timer": self.on_timer,
            "tick": self.on_tick_event,
            "send": self.on_send,
            "release": self.on_release,
            "process": self.on_process,
        }
        while self._queue and not self._done:
            ev = heapq.heappop(self._queue)
            handlers[ev.kind](ev)
        self._finish()
        self.stats["zeroed_commands"] = self.world.zeroed_commands
        return RunResult(
            scenario=s,
            samples=self.samples,
            trajectory=np.array(self.trajectory),
            tours=self.tours,
            final_states=self.states,
            final_records=dict(self.world.latest),
            end_time=self.end_time,
            converged=self.converged,
            stats=self.stats,
        )

    # -- handlers

    def on_timer(self, ev: Event) -> None:
        i = ev.robot
        if ev.payload != self._timer_version[i] or not self.running[i]:
            return
        self.states[i], out = self.algorithm.on_timer(self.configs[i], self.states[i], self.clocks[i].local(ev.t), i)
        for msg in out:
            self.send(ev.t, msg)
        self.schedule_timer(i, ev.t, after_nothing=not out)

    def on_tick_event(self, ev: Event) -> None:
        t, tick, world = ev.t, ev.payload, self.world
        if tick > 0:
            world.advance()
            self.trajectory.append(world.positions.copy())
        for obs in world.observations():
            i = obs.robot
            if not self.running[i]:
                continue
            self.stamps.world(f"/world/obs/{i}", obs, t)
            started = self.step_clock()
            local = self.clocks[i].local(t)
            self.states[i], out = self.algorithm.on_observation(self.configs[i], self.states[i], obs, local)
            self.neighbours[i] = neighbours_of(obs)
            if self.step_times is not None:
                self.step_times.append(self.step_clock() - started)
            for msg in out:
                self.send(t, msg)
        self.end_time = t
        # states published this tick reach the world before it judges convergence
        while self._queue and self._queue[0].t <= t and self._queue[0].priority == DELIVER:
            nxt = heapq.heappop(self._queue)
            (self.on_send if nxt.kind == "send" else self.on_release)(nxt)
        done = tick >= self.ticks
        if self.scenario.run.stop_on_convergence and world.converged():
            self.converged = done = True
        if tick % self.sample_every == 0 or done:
            sample = world.sample(converged=self.converged)
            self.samples.append(sample)
            self.stamps.world("/world/truth", sample, t)
            self._flush_decisions(t)
        if self.on_tick is not None:
            self.on_tick(world, self.states)
        if done:
            self._done = True
            return
        self.push((tick + 1) * self.dt, TICK, "tick", payload=tick + 1)

    def send(self, t: float, msg: Record) -> None:
        try:  # what a process's receivers would refuse is refused here too: the runtimes stay alike
            msg.check(self.limits)
        except (WireError, ValueError) as exc:
            raise AlgorithmFailure(f"algorithm {self.algorithm.name}: robot {msg.robot} sent {exc}") from None
        self.stamps.robot(f"/robot/{msg.robot}/{key_kind(self.algorithm, msg)}", msg, t)
        if isinstance(msg, TourEvent):
            self.tours[msg.robot] = list(msg.centres)
        self.push(t, DELIVER, "send", payload=msg)

    def on_send(self, ev: Event) -> None:
        """A message reaches its receivers: the world, and the sender's current neighbours."""
        t, msg, world = ev.t, ev.payload, self.world
        if isinstance(msg, CommandMsg):
            if self.running[msg.robot]:
                world.on_command(msg, now=t)
                self.stats["command"] += 1
            return
        if isinstance(msg, EventMsg):
            return
        kind = key_kind(self.algorithm, msg)
        if kind == "state":
            world.on_state(msg)
        for j in range(self.n):
            if not self._listening(j, msg):
                continue
            if self.faults is None or not self.faults[j].applies_to(kind):
                self.hand_over(j, msg)
                continue
            for now in self.faults[j].receive(kind, msg, t):
                self.hand_over(j, now)
            due = self.faults[j].next_due()
            if due is not None:
                self.push(due, DELIVER, "release", j)

    def on_release(self, ev: Event) -> None:
        assert self.faults is not None
        j = ev.robot
        for msg in self.faults[j].release(ev.t):
            self.hand_over(j, msg)
        due = self.faults[j].next_due()
        if due is not None and due > ev.t:
            self.push(due, DELIVER, "release", j)

    def _listening(self, j: int, msg: Any) -> bool:
        return self.running[j] and bool(self.world.alive[j]) and msg.robot in self.neighbours[j]

    def hand_over(self, j: int, msg: Record) -> None:
        if self._listening(j, msg):
            self.states[j], (verdict,) = self.algorithm.on_messages(self.configs[j], self.states[j], (msg,), j)
            self.stats[f"{key_kind(self.algorithm, msg)}:{verdict}"] += 1

    def on_process(self, ev: Event) -> None:
        """Pause, crash, resume and restart, as the launcher does them to processes."""
        what, duration = ev.payload
        t, i, world = ev.t, ev.robot, self.world
        if what == "pause":
            self.running[i] = False
            self._process_fault("pause", i, t)
            lease = lease_for(self.world.n)
            if duration > lease:  # its session lapses: the world sees it gone, until it resumes
                self.push(t + lease, TIMER, "process", i, ("lapse", 0.0))
            self.push(t + duration, TIMER, "process", i, ("resume", 0.0))
        elif what == "lapse":
            if not self.running[i] and world.alive[i]:
                world.drop_robot(i)
        elif what == "resume":
            self.running[i] = True
            if not world.alive[i]:
                world.revive_robot(i)
            self._process_fault("resume", i, t)
            self.schedule_timer(i, t)
        elif what == "crash":
            self.running[i] = False
            world.drop_robot(i)
            self._process_fault("crash", i, t)
            if duration > 0:
                self.push(t + duration, TIMER, "process", i, ("restart", 0.0))
        elif what == "restart":
            self.states[i] = self.algorithm.initial(self.configs[i], i)
            self.neighbours[i] = ()
            self.running[i] = True
            world.revive_robot(i)
            self._process_fault("restart", i, t)
            self.schedule_timer(i, t)

    # -- the log

    def _process_fault(self, kind: str, robot: int, t: float) -> None:
        self.stamps.world("/faults/processes", ProcessFaultMsg(kind=kind, robot=robot, t=t), t)

    def _flush_decisions(self, t: float) -> None:
        if self.faults is None:
            return
        for j, layer in enumerate(self.faults):
            batch = layer.drain()
            if batch:
                self.stamps.world(f"/faults/{j}", FaultBatch(receiver=j, decisions=tuple(batch)), t)

    def _finish(self) -> None:
        t = self.end_time
        self._flush_decisions(t)
        final = self.samples[-1] if self.samples else None
        outcome = "converged" if self.converged else "time limit"
        summary = WorldSummary(
            outcome=outcome,
            t=t,
            ticks=self.world.tick,
            missed_ticks=0,
            worst_lateness_s=0.0,
            zeroed_commands=self.world.zeroed_commands,
            received={},
            alive=int(self.world.alive.sum()),
            cost=None if final is None else final.cost,
            consensus=None if final is None else final.consensus,
        )
        self.stamps.world("/world/status", StatusMsg(status="done", t=t, reason=outcome, summary=summary), t)


def run_lockstep(scenario: Scenario, truth: Truth, **options) -> RunResult:
    """Run a scenario to its time limit or to convergence, with its clocks and faults; ``options`` are
    :class:`Lockstep`'s (clocks, sample_interval, sink, on_tick, step_times, step_clock).

    ``sink`` receives every message as a log record; ``on_tick`` sees the world after each tick;
    ``step_times``, if given, receives the duration in seconds of every robot control step, by
    ``step_clock`` (wall time by default; ``time.thread_time`` for CPU time, with one BLAS thread).
    """
    return Lockstep(scenario, truth, **options).run()


def summary(result: RunResult, truth: Truth) -> dict[str, float]:
    """The headline figures of a finished run (NaN where unknown)."""
    f = result.final
    alive = f.alive

    def finite(values: np.ndarray, reduce) -> float:
        v = values[alive]
        v = v[np.isfinite(v)]
        return float(reduce(v)) if v.size else math.nan

    cost = math.nan if f.cost is None else f.cost
    l2 = finite(f.errors.l2, np.mean)
    return {
        "end_time": result.end_time,
        "converged": float(result.converged),
        "cost": cost,
        "cost_ratio": cost / truth.kmeans_cost if truth.kmeans_cost > 0 else math.nan,
        "l2": l2,
        "linf": finite(f.errors.linf, np.mean),
        "l2_over_optimal": l2 / truth.optimal.l2,
        "max_centroid_error": finite(f.centroid_error, np.max),
        "consensus": math.nan if f.consensus is None else f.consensus,
        "max_param_error": finite(f.param_error, np.max),
        "bound": math.nan if f.bound is None else f.bound,
    }
