"""What the checkers read: one run as plain records, built from an MCAP log or from a lockstep result,
so every property is checked by the same code whichever runtime produced the run.

Times are true (simulated) seconds. From a log, an event's true time is its observation's tick times dt
(the control step happens at the observation's instant); a broadcast's true send time is its stamp (the
sender's clock) mapped back through the scenario's clock model for that robot (reading noise aside).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.clock import clock_models
from protocol.faults import network_fault_end
from protocol.config import Scenario


@dataclass
class Trace:
    scenario: Scenario
    source: str  # "log" or "lockstep"
    events: list[dict]  # robot, t, tick, event, data
    floods: list[dict]  # robot, t (true send time), stamp (its clock), seq, modes
    states: list[dict]  # robot, tick, seq, mode, phase, used
    neighbours: dict[tuple[int, int], tuple[int, ...]]  # (robot, tick) -> neighbour ids it was told
    positions: dict[int, np.ndarray]  # tick -> (n, 2) true positions
    truth_t: np.ndarray  # (T,)
    cost: np.ndarray  # (T,)
    modes: np.ndarray  # (T, n), -1 unknown
    alive: np.ndarray  # (T, n)
    consensus: np.ndarray  # (T,)
    centroid_error: np.ndarray  # (T, n)
    param_error: np.ndarray  # (T, n)
    bound: np.ndarray  # (T,)
    lyapunov: np.ndarray  # (T,) eq 18 with H under K^T a
    centres: int  # basis centres a tour can visit (inside Q)
    centre_ids: set[int]
    end_time: float
    process_faults: list[dict] = field(default_factory=list)  # kind, robot, t
    latency_note: str = ""

    @property
    def n(self) -> int:
        return self.scenario.robots.count

    @property
    def dt(self) -> float:
        return self.scenario.run.dt

    @property
    def period(self) -> float:
        return self.scenario.control.tdma_period

    @property
    def fault_free_from(self) -> float:
        """Start of the fault-free tail: no network fault and no process fault acts after it."""
        end = network_fault_end(self.scenario.faults)
        for f in self.scenario.faults.processes:
            end = max(end, f.at + f.duration)
        return end

    def dead_robots(self) -> set[int]:
        """Robots crashed and never restarted."""
        dead: set[int] = set()
        for f in sorted(self.process_faults, key=lambda f: f["t"]):
            if f["kind"] == "crash":
                dead.add(f["robot"])
            elif f["kind"] == "restart":
                dead.discard(f["robot"])
        return dead


def _centre_ids(scenario: Scenario) -> set[int]:
    from agents.core import make_geometry

    g = make_geometry(scenario)
    inside = g.region.contains(g.basis.centres, tol=1e-9)
    return {int(i) for i in np.flatnonzero(inside)}


def trace_from_lockstep(result, truth) -> Trace:
    """From a ``world.sim.lockstep.RunResult`` (its scenario is the resolved one)."""
    s = result.scenario
    dt = s.run.dt
    events = [{"robot": e.msg.robot, "t": e.t, "tick": e.msg.data.get("tick", round(e.t / dt)),
               "event": e.msg.event, "data": e.msg.data} for e in result.events]
    samples = result.samples
    arr = lambda f: np.array([f(x) for x in samples], dtype=float)  # noqa: E731
    centre_ids = _centre_ids(s)
    process = [{"kind": p["event"], "robot": p["robot"], "t": p["t"]} for p in result.process_events]
    return Trace(scenario=s, source="lockstep", events=events, floods=result.floods, states=result.states,
                 neighbours=result.neighbours, positions={k: p for k, p in enumerate(result.trajectory)},
                 truth_t=arr(lambda x: x.t), cost=arr(lambda x: x.cost),
                 modes=np.array([x.modes for x in samples]), alive=np.array([x.alive for x in samples]),
                 consensus=arr(lambda x: x.consensus), centroid_error=np.array([x.centroid_error for x in samples]),
                 param_error=np.array([x.param_error for x in samples]), bound=arr(lambda x: x.bound),
                 lyapunov=arr(lambda x: x.lyapunov),
                 centres=len(centre_ids), centre_ids=centre_ids, end_time=result.end_time,
                 process_faults=process)


def fault_decisions(run) -> list[dict]:
    """The receivers' fault decisions in a log (batches on /faults/<receiver>), one dict per message:
    t (true time), kind, sender, receiver, seq, decision, delays."""
    out = []
    for topic in run.topics:
        if not topic.startswith("/faults/") or topic == "/faults/processes":
            continue
        for batch in run.json(topic):
            if not isinstance(batch, dict):
                continue
            for row in batch.get("decisions", []):
                if isinstance(row, list) and len(row) == 6:
                    t, kind, sender, seq, decision, delays = row
                    out.append({"t": t, "kind": kind, "sender": sender, "receiver": batch.get("receiver"),
                                "seq": seq, "decision": decision, "delays": delays})
    return sorted(out, key=lambda d: (d["t"], d["receiver"]))


def trace_from_log(run) -> Trace:
    """From a ``world.analysis.runlog.RunLog``."""
    s = run.scenario
    if s is None:
        raise ValueError("the log holds no scenario metadata")
    dt = s.run.dt
    n = s.robots.count
    start = run.start_unix_ns or 0
    speedup = s.network.speedup
    events = []
    for e in run.events():
        tick = e.get("data", {}).get("tick")
        t = tick * dt if isinstance(tick, (int, float)) else math.nan  # (a rejection: no observation's instant)
        events.append({"robot": e["robot"], "t": t, "tick": tick, "event": e["event"], "data": e.get("data", {})})
    floods = []
    clocks = clock_models(s.clocks, n, s.run.seed)  # the configured clocks, to turn stamps into true times
    for i in range(n):
        for log_time, _publish, msg in run.floods(i):
            stamp = msg.get("stamp")
            t = (clocks[i].true_at(stamp) if isinstance(stamp, (int, float))
                 else (log_time - start) * 1e-9 * speedup)
            floods.append({"robot": i, "t": t, "stamp": stamp, "seq": msg.get("seq"),
                           "modes": tuple(msg.get("modes", ()))})
    states, neighbours, positions = [], {}, {}
    for i in range(n):
        for row in run.json(f"/robot/{i}/state"):
            states.append({"robot": i, "tick": row.get("tick"), "seq": row.get("seq"), "mode": row.get("mode"),
                           "phase": row.get("phase"), "used": tuple(row.get("used", ()))})
        for obs in run.observations(i):
            tick = obs.get("tick")
            neighbours[(i, tick)] = tuple(obs.get("neighbours", ()))
            positions.setdefault(tick, np.full((n, 2), np.nan))[i] = obs.get("position", [np.nan, np.nan])
    tr = run.truth
    status = run.final_status() or {}
    return Trace(scenario=s, source="log", events=events, floods=floods, states=states, neighbours=neighbours,
                 positions=positions, truth_t=tr.t, cost=tr.cost, modes=tr.modes, alive=tr.alive,
                 consensus=tr.consensus, centroid_error=tr.centroid_error, param_error=tr.param_error,
                 bound=tr.bound, lyapunov=tr.lyapunov, centres=len(_centre_ids(s)), centre_ids=_centre_ids(s),
                 end_time=float(status.get("t", tr.t[-1] if len(tr.t) else 0.0)),
                 process_faults=run.json("/faults/processes"),
                 latency_note="broadcast true times from each stamp through the scenario's clock model")
