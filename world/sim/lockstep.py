"""The in-process lockstep runner: every robot's core and the world model in one process, in simulated
time, as a small discrete-event simulation.

Events are world ticks, message deliveries and robot timers (TDMA slots by each robot's clock), taken
in (time, priority, insertion) order, so a run is bit-identical for the same scenario. Messages are
delivered to the robots subscribed to the sender (its current Voronoi neighbours), exactly as the
Zenoh runtime routes them.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents import core
from protocol.clock import ClockModel, clock_models
from protocol.config import Scenario
from protocol.faults import CollisionWindow, FaultModel
from protocol.messages import CommandMsg, EventMsg, FloodMsg, RobotStateMsg
from protocol.zenoh_transport import LEASE_MS
from world.sim.model import Sample, WorldModel
from world.sim.resolve import resolve_scenario
from world.sim.truth import Truth

_TIMER, _TICK, _DELIVER = 0, 1, 2
LEASE_S = LEASE_MS / 1000  # a paused process longer than this loses its session, as over Zenoh


@dataclass
class RobotEvent:
    t: float  # true time
    msg: EventMsg


@dataclass
class RunResult:
    scenario: Scenario
    samples: list[Sample]
    trajectory: np.ndarray  # (ticks + 1, n, 2) true positions at every tick
    events: list[RobotEvent]
    final_states: list[core.RobotState]
    end_time: float
    converged: bool
    stats: Counter = field(default_factory=Counter)
    faults: list[dict] = field(default_factory=list)  # every fault decision: t, kind, sender, receiver, seq, ...
    process_events: list[dict] = field(default_factory=list)  # pauses, crashes, restarts as they happened
    floods: list[dict] = field(default_factory=list)  # every broadcast: robot, t (true), stamp, seq, modes
    states: list[dict] = field(default_factory=list)  # every state's robot, tick, seq, mode, phase, used
    neighbours: dict[tuple[int, int], tuple[int, ...]] = field(default_factory=dict)  # (robot, tick) -> ids

    @property
    def final(self) -> Sample:
        return self.samples[-1]

    def tours(self) -> dict[int, list[int]]:
        """Basis centre ids of each robot's tour, from its ``tour`` event."""
        return {e.msg.robot: list(e.msg.data["centres"]) for e in self.events if e.msg.event == "tour"}


def run_lockstep(scenario: Scenario, truth: Truth, *, clocks: list[ClockModel] | None = None,
                 sample_interval: float | None = None,
                 on_tick: Callable[[WorldModel, list[core.RobotState]], None] | None = None,
                 step_times: list[float] | None = None) -> RunResult:
    """Run a scenario to its time limit or to convergence, with its clocks and faults.

    ``on_tick`` sees the world after each tick; ``step_times``, if given, receives the duration in seconds
    of every robot control step.
    """
    scenario = resolve_scenario(scenario, truth)
    n = scenario.robots.count
    dt = scenario.run.dt
    geometry = truth.geometry
    phi_eps = float(scenario.estimator.phi_eps_max)
    known = truth.phi_grid if scenario.run.algorithm == "clairvoyant" else None
    params = [core.make_params(scenario, i, phi_eps, geometry=geometry, known_field=known) for i in range(n)]
    states = [core.initial_state(p) for p in params]
    clocks = clocks or clock_models(scenario.clocks, n, scenario.run.seed)
    world = WorldModel(scenario, truth)
    faults = FaultModel(scenario.faults, scenario.run.seed)
    radios = [CollisionWindow(scenario.faults.airtime) for _ in range(n)] if scenario.faults.airtime > 0 else None
    running = [True] * n  # False while a robot's process is paused or crashed
    stats: Counter = Counter()
    events: list[RobotEvent] = []
    decisions: list[dict] = []
    process_events: list[dict] = []
    flood_log: list[dict] = []
    state_log: list[dict] = []
    neighbour_log: dict[tuple[int, int], tuple[int, ...]] = {}
    samples: list[Sample] = []
    trajectory = [world.positions.copy()]

    queue: list[tuple[float, int, int, tuple]] = []
    order = itertools.count()
    timer_version = [0] * n

    def push(t: float, priority: int, item: tuple) -> None:
        heapq.heappush(queue, (t, priority, next(order), item))

    def schedule_timer(i: int, t_true: float, *, after_nothing: bool = False) -> None:
        timer_version[i] += 1
        local = clocks[i].local(t_true)
        due = clocks[i].true_at(core.next_deadline(params[i], states[i], local))
        if after_nothing:  # a noisy reading said "not yet": try again a little later, never at the same t
            due = max(due, t_true + 1e-4)
        push(max(due, t_true), _TIMER, ("timer", i, timer_version[i]))

    def send(t: float, msg: core.Outgoing) -> None:
        if isinstance(msg, FloodMsg):
            flood_log.append({"robot": msg.robot, "t": t, "stamp": msg.stamp, "seq": msg.seq, "modes": msg.modes})
        elif isinstance(msg, RobotStateMsg):
            state_log.append({"robot": msg.robot, "tick": msg.tick, "seq": msg.seq, "mode": msg.mode,
                              "phase": msg.phase, "used": msg.used})
        push(t, _DELIVER, ("msg", msg))

    def hand_over(t: float, j: int, msg: RobotStateMsg | FloodMsg) -> None:
        if running[j] and world.alive[j] and msg.robot in states[j].neighbours:
            states[j], verdict = core.on_message(params[j], states[j], msg)
            stats[f"{msg.KIND}:{verdict}"] += 1

    def deliver(t: float, msg: core.Outgoing) -> None:
        if isinstance(msg, CommandMsg):
            if running[msg.robot]:
                world.on_command(msg, now=t)
                stats["command"] += 1
            return
        if isinstance(msg, EventMsg):
            events.append(RobotEvent(t=t, msg=msg))
            return
        if isinstance(msg, RobotStateMsg):
            world.on_state(msg)
        kind = "flood" if isinstance(msg, FloodMsg) else "state"
        for j in range(n):
            if not (running[j] and world.alive[j] and msg.robot in states[j].neighbours):
                continue
            if not (faults.active and faults.applies_to(kind)):
                hand_over(t, j, msg)
                continue
            decision = faults.decide(kind, msg.robot, j, msg.seq, t)
            decisions.append({"t": t, "kind": kind, "sender": msg.robot, "receiver": j, "seq": msg.seq,
                              "decision": decision.reason, "delays": list(decision.delays)})
            for delay in decision.delays:
                if radios is not None and kind == "flood" and t < scenario.faults.active_until:
                    push(t + delay, _DELIVER, ("radio", j, msg))
                elif delay > 0:
                    push(t + delay, _DELIVER, ("late", j, msg))
                else:
                    hand_over(t, j, msg)

    def release_radio(t: float, j: int) -> None:
        assert radios is not None
        for sender, seq, msg, lost in radios[j].release(t):
            if lost:
                decisions.append({"t": t, "kind": "flood", "sender": sender, "receiver": j, "seq": seq,
                                  "decision": "collision", "delays": []})
            else:
                hand_over(t, j, msg)

    def dispatch(t: float, item: tuple) -> None:
        """Message-like events: a send, a late delivery, a broadcast reaching a radio, a radio's window."""
        what = item[0]
        if what == "msg":
            deliver(t, item[1])
        elif what == "late":
            hand_over(t, item[1], item[2])
        elif what == "radio":
            _, j, msg = item
            radios[j].offer(msg.robot, msg.seq, t, msg)
            push(t + scenario.faults.airtime, _DELIVER, ("release", j))
        else:
            release_radio(t, item[1])

    for fault in scenario.faults.processes:
        push(fault.at, _TIMER, ("process", fault.kind, fault.robot, fault.duration))

    ticks = int(round(scenario.run.duration / dt))
    every = max(1, int(round((sample_interval or scenario.truth.metrics_interval) / dt)))
    for i in range(n):
        schedule_timer(i, 0.0)
    push(0.0, _TICK, ("tick", 0))
    converged = False
    end_time = 0.0
    while queue:
        t, _, _, item = heapq.heappop(queue)
        kind = item[0]
        if kind == "timer":
            _, i, version = item
            if version != timer_version[i] or not running[i]:
                continue
            states[i], out = core.on_timer(params[i], states[i], clocks[i].local(t))
            for msg in out:
                send(t, msg)
            schedule_timer(i, t, after_nothing=not out)
        elif kind in ("msg", "late", "radio", "release"):
            dispatch(t, item)
        elif kind == "process":
            _handle_process_fault(item, t, running, world, states, params, schedule_timer, push, process_events)
        else:
            tick = item[1]
            if tick > 0:
                world.advance()
                trajectory.append(world.positions.copy())
            for obs in world.observations():
                i = obs.robot
                if not running[i]:
                    continue
                neighbour_log[(i, obs.tick)] = obs.neighbours
                started = time.perf_counter()
                states[i], out = core.on_observation(params[i], states[i], obs, clocks[i].local(t))
                if step_times is not None:
                    step_times.append(time.perf_counter() - started)
                for msg in out:
                    send(t, msg)
            end_time = t
            # states published this tick reach the world before it judges convergence
            while queue and queue[0][0] <= t and queue[0][1] == _DELIVER:
                dispatch(t, heapq.heappop(queue)[3])
            done = tick >= ticks
            if scenario.run.stop_on_convergence and world.converged():
                converged, done = True, True
            if tick % every == 0 or done:
                samples.append(world.sample())
            if on_tick is not None:
                on_tick(world, states)
            if done:
                break
            push((tick + 1) * dt, _TICK, ("tick", tick + 1))
    stats["zeroed_commands"] = world.zeroed_commands
    return RunResult(scenario=scenario, samples=samples, trajectory=np.array(trajectory), events=events,
                     final_states=states, end_time=end_time, converged=converged, stats=stats, faults=decisions,
                     process_events=process_events, floods=flood_log, states=state_log, neighbours=neighbour_log)


def _handle_process_fault(item: tuple, t: float, running: list[bool], world: WorldModel,
                          states: list[core.RobotState], params: list[core.RobotParams], schedule_timer,
                          push, log: list[dict]) -> None:
    """Pause, crash, resume and restart, as the launcher does them to processes."""
    _, what, i, duration = item
    if what == "pause":
        running[i] = False
        log.append({"t": t, "robot": i, "event": "pause"})
        if duration > LEASE_S:  # its session lapses: the world sees it gone, until it resumes
            push(t + LEASE_S, _TIMER, ("process", "lapse", i, 0.0))
        push(t + duration, _TIMER, ("process", "resume", i, 0.0))
    elif what == "lapse":
        if not running[i] and world.alive[i]:
            world.drop_robot(i)
    elif what == "resume":
        running[i] = True
        if not world.alive[i]:
            world.revive_robot(i)
        log.append({"t": t, "robot": i, "event": "resume"})
        schedule_timer(i, t)
    elif what == "crash":
        running[i] = False
        world.drop_robot(i)
        log.append({"t": t, "robot": i, "event": "crash"})
        if duration > 0:
            push(t + duration, _TIMER, ("process", "restart", i, 0.0))
    elif what == "restart":
        states[i] = core.initial_state(params[i])
        running[i] = True
        world.revive_robot(i)
        log.append({"t": t, "robot": i, "event": "restart"})
        schedule_timer(i, t)


def summary(result: RunResult, truth: Truth) -> dict[str, float]:
    """The headline figures of a finished run."""
    f = result.final
    alive = f.alive
    return {
        "end_time": result.end_time,
        "converged": float(result.converged),
        "cost": f.cost,
        "cost_ratio": f.cost / truth.kmeans_cost if truth.kmeans_cost > 0 else math.nan,
        "l2": float(np.nanmean(f.errors["l2"][alive])),
        "linf": float(np.nanmean(f.errors["linf"][alive])),
        "l2_over_optimal": float(np.nanmean(f.errors["l2"][alive])) / truth.optimal.l2,
        "max_centroid_error": float(np.nanmax(f.centroid_error[alive])),
        "consensus": f.consensus,
        "max_param_error": float(np.nanmax(f.param_error[alive])),
        "bound": f.bound,
    }
