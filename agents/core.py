"""One robot's algorithm as a sans-IO core: pure functions of (params, state, input, now).

Inputs are an observation from the world, a message from a neighbour, or a timer; outputs are a new
state plus the messages to send (the velocity command among them). No sockets, no clock reads, no
randomness. ``now`` is always the robot's own clock. The lockstep runner and the Zenoh process
runtime drive these same functions.

Algorithm 1's phases: partition -> stopped (mode explore, waiting until every mode estimate is at
least explore) -> wait (n T with u = 0, tour planned) -> tour -> cover. The standard and clairvoyant
baselines start in cover.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from agents import estimator as est
from agents.geometry import (
    Cell,
    CellMoments,
    CellWindow,
    Geometry,
    estimated_moments,
    field_moments,
    make_geometry,
    voronoi_cell,
)
from agents.tour import plan_tour
from protocol.flooding import (
    FloodState,
    Mode,
    broadcast_due,
    initial_flood,
    mark_broadcast,
    merge,
    next_broadcast_time,
    set_own_mode,
)
from protocol.records import (
    CommandMsg,
    EventMsg,
    FloodMsg,
    ModeEvent,
    Observation,
    PhaseEvent,
    RejectedEvent,
    RobotStateMsg,
    TourEvent,
)
from protocol.scenario import Scenario

Algorithm = Literal["robust", "standard", "clairvoyant"]
Outgoing = RobotStateMsg | FloodMsg | CommandMsg | EventMsg

PHASE_MODE = {
    "partition": Mode.PARTITION,
    "stopped": Mode.EXPLORE,
    "wait": Mode.EXPLORE,
    "tour": Mode.EXPLORE,
    "cover": Mode.COVER,
}


@dataclass(frozen=True, eq=False)
class RobotParams:
    robot: int
    n: int
    algorithm: Algorithm
    geometry: Geometry
    estimator: est.EstimatorParams
    gain: float
    v_max: float
    eps_partition: float
    tdma_period: float
    tdma_offset: float
    dt: float  # nominal control period, used to arrive exactly at tour waypoints
    tour_centres: np.ndarray  # (c, 2) the basis centres inside Q, the ones a tour can visit
    known_field: np.ndarray | None = None  # clairvoyant only: true phi on the integration grid


def make_params(
    scenario: Scenario,
    robot: int,
    phi_eps_max: float,
    *,
    geometry: Geometry | None = None,
    known_field: np.ndarray | None = None,
    algorithm: Algorithm | None = None,
) -> RobotParams:
    """Robot ``robot``'s constants for ``algorithm`` (default: the scenario's run.algorithm)."""
    geometry = geometry or make_geometry(scenario)
    e = scenario.estimator
    algorithm = algorithm or scenario.run.algorithm  # type: ignore[assignment]
    if algorithm not in ("robust", "standard", "clairvoyant"):
        raise ValueError(f"agents.core runs the paper's algorithms, not {algorithm!r}")
    if algorithm == "clairvoyant" and known_field is None:
        raise ValueError("the clairvoyant baseline needs the true field on the grid (known_field)")
    centres = geometry.basis.centres
    centres = centres[geometry.region.contains(centres, tol=1e-9)]
    return RobotParams(
        robot=robot,
        n=scenario.robots.count,
        algorithm=algorithm,
        geometry=geometry,
        estimator=est.EstimatorParams(
            a_min=e.a_min,
            a_max=e.a_max,
            lambda0=e.lambda0,
            gamma=e.gamma,
            zeta=e.zeta,
            gain=scenario.control.gain,
            adaptation_gain=e.adaptation_gain,
            dead_zone=e.dead_zone if algorithm == "robust" else "off",
            phi_eps_max=phi_eps_max,
            courant=e.substep_courant,
            max_substeps=e.max_substeps,
            leakage=e.leakage,
            consensus_weights=e.consensus_weights,
        ),
        gain=scenario.control.gain,
        v_max=scenario.control.v_max,
        eps_partition=scenario.control.eps_partition,
        tdma_period=scenario.control.tdma_period,
        tdma_offset=scenario.control.tdma_offset,
        dt=scenario.run.dt,
        tour_centres=centres,
        known_field=known_field,
    )


@dataclass(frozen=True, eq=False)
class Neighbour:
    position: np.ndarray
    a_hat: np.ndarray
    seq: int


@dataclass(frozen=True, eq=False)
class RobotState:
    a_hat: np.ndarray  # (m,)
    info: est.Information
    flood: FloodState
    phase: str
    position: np.ndarray | None = None  # None until the first observation
    last_sample: np.ndarray | None = None  # (3,) x, y, phi: where the path integral resumes
    last_time: float | None = None  # world time of the last observation
    neighbours: tuple[int, ...] = ()
    known: Mapping[int, Neighbour] = field(default_factory=dict)
    wait_until: float = math.inf
    tour: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tour_index: int = 0
    seq: Mapping[str, int] = field(default_factory=dict)  # next sequence number per message kind


def initial_state(params: RobotParams) -> RobotState:
    m = params.geometry.basis.m
    start_phase = "partition" if params.algorithm == "robust" else "cover"
    return RobotState(
        a_hat=np.full(m, params.estimator.a_min),
        info=est.initial_information(m, params.estimator.lambda0),
        flood=initial_flood(
            params.robot, params.n, params.tdma_period, PHASE_MODE[start_phase], offset=params.tdma_offset
        ),
        phase=start_phase,
    )


def _next_seq(state: RobotState, kind: str) -> tuple[int, dict[str, int]]:
    seqs = dict(state.seq)
    seq = seqs.get(kind, 0)
    seqs[kind] = seq + 1
    return seq, seqs


# ----------------------------------------------------------------------------- the control step


def _moments(params: RobotParams, window: CellWindow, a_hat: np.ndarray, position: np.ndarray) -> CellMoments:
    moments = estimated_moments(params.geometry.grid, window, a_hat, position)
    if params.known_field is not None:
        mass, centroid = field_moments(window, params.known_field, position)
        moments = replace(moments, mass=mass, centroid=centroid)
    return moments


def _saturate(u: np.ndarray, v_max: float) -> np.ndarray:
    speed = float(np.hypot(u[0], u[1]))
    return u * (v_max / speed) if speed > v_max else u


def on_observation(
    params: RobotParams, state: RobotState, obs: Observation, now: float
) -> tuple[RobotState, list[Outgoing]]:
    """Algorithm 1's control step, with the adaptation law integrated since the last observation."""
    position = obs.position
    samples = obs.samples
    info = state.info
    if params.algorithm != "clairvoyant":
        path = samples if state.last_sample is None else np.vstack([state.last_sample[None, :], samples])
        info = est.accumulate_path(info, params.geometry.basis, path[:, :2], path[:, 2])
    neighbours = tuple(sorted(set(obs.neighbours) - {params.robot}))
    known = {j: v for j, v in state.known.items() if j in neighbours}
    used = tuple(j for j in neighbours if j in known)
    cell = voronoi_cell(params.geometry.region, position, {j: known[j].position for j in used})
    window = params.geometry.grid.window(cell)
    # The moments under this tick's a_hat serve both the control and the adaptation law.
    moments = _moments(params, window, state.a_hat, position)

    a_hat = state.a_hat
    if params.algorithm != "clairvoyant" and state.last_time is not None:
        lengths = cell.edge_lengths()
        pairs = [(lengths[j], known[j].a_hat) for j in used if lengths.get(j, 0.0) > 0.0]
        neighbours_eq9 = est.consensus_neighbours(pairs, a_hat.size, params.estimator.consensus_weights)
        a_hat, _ = est.adapt(state.a_hat, info, moments, neighbours_eq9, params.estimator, obs.stamp - state.last_time)
    state = replace(
        state,
        info=info,
        position=position,
        last_sample=samples[-1].copy(),
        neighbours=neighbours,
        known=known,
        a_hat=a_hat,
        last_time=obs.stamp,
    )

    state, velocity, events = _control(params, state, cell, moments, now)
    seqs = dict(state.seq)
    out: list[Outgoing] = []

    def seq(kind: str) -> int:
        seqs[kind] = seqs.get(kind, 0) + 1
        return seqs[kind] - 1

    for cls, data in events:
        out.append(cls(robot=params.robot, seq=seq("event"), stamp=now, tick=obs.tick, **data))
    out.append(
        RobotStateMsg(
            robot=params.robot,
            seq=seq("state"),
            stamp=now,
            tick=obs.tick,
            position=position,
            a_hat=a_hat,
            mode=int(state.flood.own),
            phase=state.phase,
            used=used,
            centroid=moments.centroid,
            lam_max=info.lam_max,
            lam_min=info.lam_min,
            beta_norm=info.beta_norm,
            mass=moments.mass,
        )
    )
    out.append(CommandMsg(robot=params.robot, seq=seq("command"), stamp=now, tick=obs.tick, velocity=velocity))
    return replace(state, seq=seqs), out


Happening = tuple[type[EventMsg], dict]  # an event's record type and its own fields


def _control(
    params: RobotParams, state: RobotState, cell: Cell, moments: CellMoments, now: float
) -> tuple[RobotState, np.ndarray, list[Happening]]:
    """Algorithm 1: the phase machine and the velocity for this step."""
    p = state.position
    assert p is not None  # the caller has just set it
    events: list[Happening] = []
    zero = np.zeros(2)

    if state.phase == "partition":
        mine = params.tour_centres[cell.contains(params.tour_centres)]
        if len(mine) == 0:  # an empty cluster: head for the nearest centre so we own one
            target = params.tour_centres[np.argmin(np.linalg.norm(params.tour_centres - p, axis=1))]
        else:
            target = mine.mean(axis=0)
        if float(np.linalg.norm(target - p)) < params.eps_partition and len(mine) > 0:
            state = replace(state, phase="stopped", flood=set_own_mode(state.flood, Mode.EXPLORE))
            events.append((ModeEvent, {"mode": "explore", "phase": "stopped"}))
        else:
            return state, _saturate(params.gain * (target - p), params.v_max), events

    if state.phase == "stopped":
        if not state.flood.all_at_least(Mode.EXPLORE):
            return state, zero, events
        mine = params.tour_centres[cell.contains(params.tour_centres)]
        order = plan_tour(p, mine)
        tour = mine[order]
        wait_until = now + params.n * params.tdma_period
        state = replace(state, phase="wait", tour=tour, tour_index=0, wait_until=wait_until)
        centre_ids = _centre_ids(params, tour)
        events.append(
            (
                TourEvent,
                {
                    "waypoints": tour,
                    "centres": tuple(centre_ids),
                    "start": p,
                    "wait_until": wait_until,
                    "modes": state.flood.modes,
                },
            )
        )

    if state.phase == "wait":
        if now < state.wait_until:
            return state, zero, events
        state = replace(state, phase="tour")
        events.append((PhaseEvent, {"phase": "tour"}))

    if state.phase == "tour":
        index = state.tour_index
        while index < len(state.tour) and float(np.linalg.norm(state.tour[index] - p)) <= 1e-9:
            index += 1
        state = replace(state, tour_index=index)
        if index < len(state.tour):
            delta = state.tour[index] - p
            dist = float(np.hypot(delta[0], delta[1]))
            speed = min(params.v_max, dist / params.dt)
            return state, delta * (speed / dist), events
        state = replace(state, phase="cover", flood=set_own_mode(state.flood, Mode.COVER))
        events.append((ModeEvent, {"mode": "cover", "phase": "cover"}))

    # cover: eq 14, unsaturated
    return state, params.gain * (moments.centroid - p), events


def _centre_ids(params: RobotParams, points: np.ndarray) -> list[int]:
    """Basis indices of tour waypoints (they are basis centres)."""
    centres = params.geometry.basis.centres
    if len(points) == 0:
        return []
    d = np.linalg.norm(centres[None, :, :] - points[:, None, :], axis=2)
    return [int(i) for i in d.argmin(axis=1)]


# ----------------------------------------------------------------------------- messages and timers


def on_message(params: RobotParams, state: RobotState, msg: RobotStateMsg | FloodMsg) -> tuple[RobotState, str]:
    """Take in a neighbour's state or flood tuple. Returns the new state and a verdict:
    ``"used"``, or the reason it was dropped (``"not-neighbour"``, ``"self"``, ``"stale"``)."""
    state, (verdict,) = on_messages(params, state, (msg,))
    return state, verdict


def on_messages(
    params: RobotParams, state: RobotState, msgs: Sequence[RobotStateMsg | FloodMsg]
) -> tuple[RobotState, list[str]]:
    """``on_message`` for each of ``msgs`` in turn, with one verdict each; the new state is built once."""
    known: dict[int, Neighbour] | None = None  # a copy, once a state is used
    flood = state.flood
    verdicts = []
    for msg in msgs:
        sender = msg.robot
        if sender == params.robot:
            verdicts.append("self")
        elif sender not in state.neighbours:
            verdicts.append("not-neighbour")
        elif isinstance(msg, FloodMsg):
            flood = merge(flood, msg.modes)
            verdicts.append("used")
        else:
            previous = (state.known if known is None else known).get(sender)
            if previous is not None and msg.seq <= previous.seq:
                verdicts.append("stale")
                continue
            if known is None:
                known = dict(state.known)
            known[sender] = Neighbour(position=msg.position, a_hat=msg.a_hat, seq=msg.seq)
            verdicts.append("used")
    if known is not None:
        state = replace(state, known=known, flood=flood)
    elif flood is not state.flood:
        state = replace(state, flood=flood)
    return state, verdicts


def on_timer(params: RobotParams, state: RobotState, now: float) -> tuple[RobotState, list[Outgoing]]:
    """Algorithm 2's broadcast, if our TDMA slot is open and we have not broadcast this period."""
    if not broadcast_due(state.flood, now):
        return state, []
    seq, seqs = _next_seq(state, "flood")
    msg = FloodMsg(robot=params.robot, seq=seq, stamp=now, modes=state.flood.modes)
    return replace(state, flood=mark_broadcast(state.flood, now), seq=seqs), [msg]


def rejected(
    params: RobotParams, state: RobotState, *, key: str, reason: str, count: int, now: float
) -> tuple[RobotState, RejectedEvent]:
    """The log's note of a rejected message, numbered in the robot's event sequence."""
    seq, seqs = _next_seq(state, "event")
    return replace(state, seq=seqs), RejectedEvent(
        robot=params.robot, seq=seq, stamp=now, key=key[:400], reason=reason[:400], count=count
    )


def take_event_seq(state: RobotState) -> tuple[RobotState, int]:
    """The next number of the robot's event sequence, for an event the runtime writes itself."""
    seq, seqs = _next_seq(state, "event")
    return replace(state, seq=seqs), seq


def next_deadline(params: RobotParams, state: RobotState, now: float) -> float:
    """The robot-clock time at which ``on_timer`` next has something to do."""
    return next_broadcast_time(state.flood, now)
