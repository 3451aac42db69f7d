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
from protocol.clock import PERFECT, ClockModel
from protocol.config import Scenario
from protocol.messages import CommandMsg, EventMsg, FloodMsg, RobotStateMsg
from world.model import Sample, WorldModel
from world.truth import Truth

_TIMER, _TICK, _DELIVER = 0, 1, 2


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

    @property
    def final(self) -> Sample:
        return self.samples[-1]

    def tours(self) -> dict[int, list[int]]:
        """Basis centre ids of each robot's tour, from its ``tour`` event."""
        return {e.msg.robot: list(e.msg.data["centres"]) for e in self.events if e.msg.event == "tour"}


def phi_eps_for_robots(scenario: Scenario, truth: Truth) -> float:
    configured = scenario.estimator.phi_eps_max
    return truth.optimal.phi_eps_max if configured == "auto" else float(configured)


def run_lockstep(scenario: Scenario, truth: Truth, *, clocks: list[ClockModel] | None = None,
                 sample_interval: float | None = None,
                 on_tick: Callable[[WorldModel, list[core.RobotState]], None] | None = None,
                 step_times: list[float] | None = None) -> RunResult:
    """Run a scenario to its time limit or to convergence. ``on_tick`` sees the world after each tick;
    ``step_times``, if given, receives the duration in seconds of every robot control step."""
    n = scenario.robots.count
    dt = scenario.run.dt
    geometry = truth.geometry
    phi_eps = phi_eps_for_robots(scenario, truth)
    known = truth.phi_grid if scenario.run.algorithm == "clairvoyant" else None
    params = [core.make_params(scenario, i, phi_eps, geometry=geometry, known_field=known) for i in range(n)]
    states = [core.initial_state(p) for p in params]
    clocks = clocks or [PERFECT] * n
    world = WorldModel(scenario, truth)
    stats: Counter = Counter()
    events: list[RobotEvent] = []
    samples: list[Sample] = []
    trajectory = [world.positions.copy()]

    queue: list[tuple[float, int, int, tuple]] = []
    order = itertools.count()
    timer_version = [0] * n

    def push(t: float, priority: int, item: tuple) -> None:
        heapq.heappush(queue, (t, priority, next(order), item))

    def schedule_timer(i: int, t_true: float) -> None:
        timer_version[i] += 1
        local = clocks[i].local(t_true)
        due = clocks[i].true_at(core.next_deadline(params[i], states[i], local))
        push(max(due, t_true), _TIMER, ("timer", i, timer_version[i]))

    def send(t: float, msg: core.Outgoing) -> None:
        push(t, _DELIVER, ("msg", msg))

    def deliver(t: float, msg: core.Outgoing) -> None:
        if isinstance(msg, CommandMsg):
            world.on_command(msg, now=t)
            stats["command"] += 1
            return
        if isinstance(msg, EventMsg):
            events.append(RobotEvent(t=t, msg=msg))
            return
        if isinstance(msg, RobotStateMsg):
            world.on_state(msg)
        for j in range(n):
            if world.alive[j] and msg.robot in states[j].neighbours:
                states[j], verdict = core.on_message(params[j], states[j], msg)
                stats[f"{msg.KIND}:{verdict}"] += 1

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
            if version != timer_version[i] or not world.alive[i]:
                continue
            states[i], out = core.on_timer(params[i], states[i], clocks[i].local(t))
            for msg in out:
                send(t, msg)
            schedule_timer(i, t)
        elif kind == "msg":
            deliver(t, item[1])
        else:
            tick = item[1]
            if tick > 0:
                world.advance()
                trajectory.append(world.positions.copy())
            for obs in world.observations():
                i = obs.robot
                started = time.perf_counter()
                states[i], out, _ = core.on_observation(params[i], states[i], obs, clocks[i].local(t))
                if step_times is not None:
                    step_times.append(time.perf_counter() - started)
                for msg in out:
                    send(t, msg)
            end_time = t
            # states published this tick reach the world before it judges convergence
            while queue and queue[0][0] <= t and queue[0][1] == _DELIVER:
                _, _, _, pending = heapq.heappop(queue)
                deliver(t, pending[1])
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
                     final_states=states, end_time=end_time, converged=converged, stats=stats)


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
