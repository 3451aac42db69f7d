"""A recorded run as records and arrays: the base of ``rac inspect``, ``rac plot`` and ``rac check``, and a
Python API for notebooks.

A ``RunLog`` is filled by a ``RunLogBuilder`` one record at a time, from either runtime: ``read_run``
streams an MCAP file through it (every payload decoded with its topic's strict decoder; one that does
not decode is counted, not read), and the lockstep runner can hand it its records directly
(``RunLogBuilder`` is a log sink). Only what the analysis uses is kept, in columns, so reading a log
takes memory in proportion to the run's size, not to its bytes.

>>> run = read_run("logs/<run-id>.mcap")                    # doctest: +SKIP
>>> run.damage.describe()                                    # doctest: +SKIP
'intact (85 chunks, CRCs checked)'
>>> t, cost = run.truth.t, run.truth.cost                    # (T,) ground truth  # doctest: +SKIP
>>> p = run.trajectories.positions                           # (ticks, n, 2)  # doctest: +SKIP
>>> s = run.states; s.tick[s.of(0)]                          # robot 0's states  # doctest: +SKIP
>>> phi_hat = run.phi_hat(0)                                 # (Ny, Nx) its final estimate  # doctest: +SKIP
>>> run.phase_intervals(0)                                   # [(start, end, phase), ...]  # doctest: +SKIP
>>> f = run.faults                                           # fault decisions as (F,) arrays  # doctest: +SKIP

Times: ``log_time`` is the recorder's receive time (Unix ns); ``run_time(log_time)`` converts it to run
seconds; events and observations carry their tick, and tick * dt is the true (world) time.
"""

from __future__ import annotations

import io
import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from agents.basis import GaussianBasis
from protocol import foxglove
from protocol.clock import clock_models
from protocol.config import scenario_from_dict
from protocol.errors import ConfigError, LogReadError, WireError
from protocol.keys import REJECTED_TOPIC, decode_topic
from protocol.reading import Damage, LogFile, RawMessage, scan_log
from protocol.recording import SequenceTracker
from protocol.records import (
    BasisInfo,
    EventMsg,
    FaultBatch,
    FloodMsg,
    ModeEvent,
    Observation,
    PhaseEvent,
    ProcessFaultMsg,
    RecorderSummary,
    RobotStateMsg,
    RunContext,
    SequenceCounts,
    StartMsg,
    StatusMsg,
    TourEvent,
    TruthMsg,
)
from protocol.scenario import Scenario
from protocol.wire import MODE_NAMES, Limits, decode
from world.analysis.tables import (
    FaultColumns,
    FaultTable,
    FloodColumns,
    FloodTable,
    NeighbourCheck,
    ObservationColumns,
    StateColumns,
    StateTable,
    Trajectories,
    TruthSeries,
)

__all__ = ["MODE_NAMES", "ChannelStats", "EventRecord", "ModeChange", "RunLog", "RunLogBuilder", "read_run",
           "sender_of"]


@dataclass
class ChannelStats:
    """One topic's traffic: count, payload bytes, first and last log_time (Unix ns)."""

    topic: str
    schema: str
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0


@dataclass(frozen=True)
class EventRecord:
    """A robot event with its true time (tick * dt of the observation it acted on) and its receive time."""

    t: float
    log_time: int
    event: EventMsg


@dataclass(frozen=True)
class ModeChange:
    """A robot entering a mode or a phase."""

    robot: int
    t: float  # true time (s): tick * dt of the observation it acted on
    stamp: float  # the robot's own clock (s since the start)
    received: float  # run time of the recorder's receive time (s; delivery latency included)
    kind: str  # "mode" or "phase"
    value: str  # the mode (partition, explore, cover) or phase (stopped, wait, tour, cover)


def sender_of(topic: str) -> str:
    """Who publishes a topic: ``robot 3`` (/robot/3/..., /faults/3), ``launcher``, ``recorder`` or ``world``."""
    parts = topic.strip("/").split("/")
    if parts[0] == "robot" and len(parts) >= 2:
        return f"robot {parts[1]}"
    if parts[0] == "faults" and len(parts) == 2:
        return "launcher" if parts[1] == "processes" else f"robot {parts[1]}"
    if parts[0] in ("_recorder", "recorder"):
        return "recorder"
    return "world"


class RunLogBuilder:
    """Collects a run's records into a RunLog; a log sink (``add``) and the reader's consumer (``raw``)."""

    def __init__(self, *, scenario: Scenario | None = None, context: RunContext | None = None) -> None:
        self.file = LogFile(path=Path(""))
        self.scenario = scenario
        self.basis = None if context is None else context.basis
        self.grids: dict[str, np.ndarray] = {} if context is None else {
            "phi": context.phi.array, "phi_optimal": context.phi_optimal.array}
        self.limits = Limits.of(scenario) if scenario is not None else Limits(n=10_000, m=-1)
        self.channels: dict[str, ChannelStats] = {}
        self.sequences = SequenceTracker()
        self.truth: list[TruthMsg] = []
        self.states = StateColumns()
        self.first_state: dict[int, RobotStateMsg] = {}
        self.last_state: dict[int, RobotStateMsg] = {}
        self.events: list[EventRecord] = []
        self.floods = FloodColumns()
        self.observations = ObservationColumns()
        self.neighbour_check = NeighbourCheck()
        self.faults = FaultColumns()
        self.process_faults: list[ProcessFaultMsg] = []
        self.world_log: list[foxglove.LogLine] = []
        self.statuses: list[StatusMsg] = []
        self.start: StartMsg | None = None
        self.rejected = 0
        self.records = 0
        self.max_robot = -1

    # -- in

    def raw(self, message: RawMessage) -> None:
        """A message as stored: decoded with its topic's record, or counted as undecodable."""
        self._count(message.topic, message.schema, len(message.data), message.log_time)
        if message.topic == REJECTED_TOPIC:
            self.rejected += 1
            return
        self.sequences.see(message.topic, message.sequence)
        try:
            record = decode_topic(message.topic, message.data, self.limits)
        except WireError as exc:
            self.file.damage.note_undecodable(message.topic, str(exc))
            return
        self._take(message.topic, record, message.log_time, message.publish_time)

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        """A record of a run in progress (a lockstep run's): taken as it is."""
        self._count(topic, "", 0, log_time)
        self.sequences.see(topic, sequence)
        self._take(topic, record, log_time, publish_time)

    def _count(self, topic: str, schema: str, size: int, log_time: int) -> None:
        stats = self.channels.get(topic)
        if stats is None:
            stats = self.channels[topic] = ChannelStats(topic=topic, schema=schema, first_ns=log_time, last_ns=log_time)
        stats.count += 1
        stats.bytes += size
        stats.first_ns = min(stats.first_ns, log_time)
        stats.last_ns = max(stats.last_ns, log_time)

    def _take(self, topic: str, record: Any, log_time: int, publish_time: int) -> None:
        self.records += 1
        robot = getattr(record, "robot", -1)
        if isinstance(robot, int) and robot > self.max_robot and not isinstance(record, ProcessFaultMsg):
            self.max_robot = robot
        if isinstance(record, RobotStateMsg):
            self.states.add(record, log_time, publish_time)
            self.first_state.setdefault(record.robot, record)
            previous = self.last_state.get(record.robot)
            if previous is None or record.seq >= previous.seq or record.seq == 0:
                self.last_state[record.robot] = record
            self.neighbour_check.add(record, self.observations)
        elif isinstance(record, Observation):
            self.observations.add(record)
        elif isinstance(record, TruthMsg):
            self.truth.append(record)
        elif isinstance(record, EventMsg):
            tick = getattr(record, "tick", None)
            dt = self.scenario.run.dt if self.scenario is not None else None
            t = tick * dt if tick is not None and dt is not None else math.nan
            self.events.append(EventRecord(t=t, log_time=log_time, event=record))
        elif isinstance(record, FloodMsg):
            self.floods.add(record, log_time)
        elif isinstance(record, FaultBatch):
            self.faults.add(record)
        elif isinstance(record, ProcessFaultMsg):
            self.process_faults.append(record)
        elif isinstance(record, foxglove.LogLine):
            if len(self.world_log) < 10_000:
                self.world_log.append(record)
        elif isinstance(record, StatusMsg):
            self.statuses.append(record)
        elif isinstance(record, StartMsg) and self.start is None:
            self.start = record

    def metadata(self, log: LogFile) -> None:
        """The scenario, the basis and the grids a file carries, as far as they are not known yet."""
        self.file = log
        toml = log.metadata.get("scenario", {}).get("toml")
        if toml is not None and self.scenario is None:
            try:
                self.scenario = scenario_from_dict(tomllib.loads(toml))
                self.limits = Limits.of(self.scenario)
            except (tomllib.TOMLDecodeError, ConfigError, RecursionError) as exc:
                log.damage.note_undecodable("metadata scenario", str(exc))
        raw = log.attachments.get("basis.json")
        if raw is not None and self.basis is None:
            try:
                self.basis = decode(BasisInfo, raw, None)
            except WireError as exc:
                log.damage.note_undecodable("attachment basis.json", str(exc))
        for name in ("phi", "phi_optimal"):
            blob = log.attachments.get(f"{name}.npy")
            if blob is not None and name not in self.grids:
                try:
                    grid = np.load(io.BytesIO(blob), allow_pickle=False)
                except (ValueError, OSError, EOFError) as exc:
                    log.damage.note_undecodable(f"attachment {name}.npy", str(exc))
                    continue
                if grid.ndim == 2 and grid.dtype.kind == "f":
                    self.grids[name] = grid

    # -- out

    def finish(self) -> RunLog:
        self.neighbour_check.settle(self.observations)
        return RunLog(self)


class RunLog:
    """A recorded run (see the module's docstring)."""

    def __init__(self, b: RunLogBuilder) -> None:
        self.path = b.file.path
        self.file_bytes = b.file.file_bytes
        self.damage: Damage = b.file.damage
        self.metadata = b.file.metadata
        self.profile = b.file.profile
        self.scenario = b.scenario
        self.basis: BasisInfo | None = b.basis
        self.grids = b.grids
        self.n = b.scenario.robots.count if b.scenario is not None else b.max_robot + 1
        self.channels = dict(sorted(b.channels.items()))
        self.sequences: SequenceCounts = b.sequences.counts()
        self.records = b.records
        self.rejected = b.rejected
        self.truth = TruthSeries.of(b.truth, self.n)
        self.last_truth: TruthMsg | None = b.truth[-1] if b.truth else None
        self.states: StateTable = b.states.table()
        self.first_states = [b.first_state.get(i) for i in range(self.n)]
        self.final_states = [b.last_state.get(i) for i in range(self.n)]
        self.events = sorted(b.events, key=lambda e: (e.event.stamp, e.event.robot))
        self.start = b.start
        self.floods: FloodTable = b.floods.table(self.n, self._flood_true_time())
        self.trajectories: Trajectories = b.observations.trajectories(self.n)
        self._observations = b.observations
        self.neighbour_check = b.neighbour_check
        self.faults: FaultTable = b.faults.table()
        self.process_faults = b.process_faults
        self.world_log = b.world_log
        self.statuses = b.statuses

    # -- what the run was

    @property
    def run_id(self) -> str:
        return self.metadata.get("run", {}).get("run_id", self.path.stem)

    @property
    def topics(self) -> list[str]:
        return list(self.channels)

    @property
    def dt(self) -> float | None:
        return self.scenario.run.dt if self.scenario is not None else None

    @property
    def m(self) -> int:
        return 0 if self.basis is None else self.basis.m

    @property
    def start_unix_ns(self) -> int | None:
        return None if self.start is None else self.start.start_unix_ns

    @property
    def speedup(self) -> float:
        """Simulated seconds per wall second: from the start message, else the scenario, else 1."""
        if self.start is not None:
            return self.start.speedup
        return self.scenario.network.speedup if self.scenario is not None else 1.0

    def run_time(self, unix_ns: np.ndarray | int) -> np.ndarray:
        """Run (simulated) seconds of recorder times: (log_time - start) * speedup / 1e9. Before the start
        message is known, the first message's log_time stands in for the start."""
        start = self.start_unix_ns
        if start is None:
            start = min((c.first_ns for c in self.channels.values()), default=0)
        return (np.asarray(unix_ns, dtype=np.int64) - start) * (self.speedup / 1e9)

    @cached_property
    def recorder_summary(self) -> RecorderSummary | None:
        """The recorder's closing counts and sequence gaps (None if it never finished or it does not decode)."""
        raw = self.metadata.get("recorder", {}).get("summary")
        if raw is None:
            return None
        try:
            return decode(RecorderSummary, raw.encode(), None)
        except WireError:
            return None

    @cached_property
    def basis_functions(self) -> GaussianBasis | None:
        """The Gaussian basis of eq 4 from ``basis.json`` (None when the attachment is missing)."""
        b = self.basis
        return None if b is None else GaussianBasis(cx=np.asarray(b.cx), cy=np.asarray(b.cy), sigma=b.sigma)

    @property
    def kmeans_cost(self) -> float | None:
        """The near-optimal (weighted k-means) cost H*: from ``basis.json``, else from the world's final
        summary (its cost over its cost ratio); None when neither holds it."""
        value = None if self.basis is None else self.basis.kmeans_cost
        if value is not None and value > 0:
            return float(value)
        final = self.final_status
        summary = final.summary if final is not None else None
        if summary is not None and summary.cost and summary.cost_ratio and summary.cost > 0 and summary.cost_ratio > 0:
            return summary.cost / summary.cost_ratio
        return None

    def grid(self, name: str) -> np.ndarray | None:
        """An attached grid: ``phi`` (true) or ``phi_optimal`` (K^T a of the LP), (Ny, Nx)."""
        return self.grids.get(name)

    def evaluate_basis(self, a: np.ndarray) -> np.ndarray | None:
        """K^T a on the attached integration grid: a (m,) -> (Ny, Nx), rows = y (None without a basis)."""
        basis, b = self.basis_functions, self.basis
        if basis is None or b is None or np.asarray(a).size != b.m:
            return None
        return basis.on_grid(np.asarray(a, dtype=float), basis.factor_x(np.asarray(b.grid_x)),
                             basis.factor_y(np.asarray(b.grid_y)))

    def final_a_hat(self) -> np.ndarray:
        """(n, m) each robot's last parameter estimate a_hat (NaN rows for robots without a state)."""
        out = np.full((self.n, self.m), np.nan)
        for i, state in enumerate(self.final_states):
            if state is not None and state.a_hat.size == self.m:
                out[i] = state.a_hat
        return out

    def phi_hat(self, robot: int) -> np.ndarray | None:
        """Robot ``robot``'s last estimate phi_hat = K^T a_hat on the integration grid, (Ny, Nx)."""
        state = self.final_states[robot] if 0 <= robot < self.n else None
        return None if state is None else self.evaluate_basis(state.a_hat)

    @property
    def final_status(self) -> StatusMsg | None:
        done = [s for s in self.statuses if s.status in ("done", "failed")]
        return done[-1] if done else None

    @property
    def end_time(self) -> float:
        """True time the run ended: the world's final status, else its last truth sample."""
        final = self.final_status
        if final is not None:
            return final.t
        return self.last_truth.t if self.last_truth is not None else 0.0

    def missing(self) -> list[str]:
        """What a complete log has and this one lacks, one phrase each (empty for a complete log)."""
        out = []
        if self.damage.truncated:
            last = max((c.last_ns for c in self.channels.values()), default=None)
            at = f"{float(self.run_time(last)):.2f}" if last is not None else "nan"
            out.append(f"everything recorded after the last complete chunk (messages end at run time {at} s)")
        for name, what in (("run", "the run metadata"), ("scenario", "the scenario"),
                           ("stop", "the stop record"), ("recorder", "the recorder's summary (gaps are "
                                                                     "recomputed from the records)")):
            if name not in self.metadata:
                out.append(what)
        for name, present in (("phi.npy", "phi" in self.grids), ("phi_optimal.npy", "phi_optimal" in self.grids),
                              ("basis.json", self.basis is not None)):
            if not present:
                out.append(f"attachment {name}")
        if self.final_status is None:
            out.append("the world's final status")
        if self.last_truth is None:
            out.append("ground-truth samples")
        return out

    # -- what the robots did

    def events_of(self, robot: int) -> list[EventRecord]:
        return [e for e in self.events if e.event.robot == robot]

    def neighbours_at(self, robot: int, tick: int) -> tuple[int, ...] | None:
        return self._observations.neighbours_at(robot, tick)

    def mode_changes(self, robot: int | None = None) -> list[ModeChange]:
        """Mode and phase changes from the robots' events, by robot then time. The start phase is not an
        event: see ``initial_phase``."""
        robots = range(self.n) if robot is None else [robot]
        out = []
        for i in robots:
            for e in sorted(self.events_of(i), key=lambda e: e.log_time):
                ev = e.event
                received = float(self.run_time(e.log_time))
                if isinstance(ev, ModeEvent):
                    out.append(ModeChange(i, e.t, ev.stamp, received, "mode", ev.mode))
                elif isinstance(ev, PhaseEvent):
                    out.append(ModeChange(i, e.t, ev.stamp, received, "phase", ev.phase))
        return out

    def initial_phase(self, robot: int) -> str | None:
        """The phase of a robot's first state message."""
        first = self.first_states[robot] if 0 <= robot < self.n else None
        return None if first is None else first.phase

    def phase_intervals(self, robot: int) -> list[tuple[float, float, str]]:
        """(start, end, phase) in true time (s), from the robot's first state message to its last. Phases
        change at its events: mode explore -> stopped, a tour planned -> wait, phase tour -> tour, mode
        cover -> cover (and mode partition -> partition, after a restart)."""
        first, last = self.first_states[robot], self.final_states[robot]
        dt = self.dt
        if first is None or last is None or dt is None:
            return []
        phase, start, end = first.phase, first.tick * dt, last.tick * dt
        out = []
        for e in sorted(self.events_of(robot), key=lambda e: e.log_time):
            ev = e.event
            new = None
            if isinstance(ev, ModeEvent):
                new = {"explore": "stopped", "cover": "cover", "partition": "partition"}[ev.mode]
            elif isinstance(ev, TourEvent):
                new = "wait"
            elif isinstance(ev, PhaseEvent):
                new = ev.phase
            if new is None or new == phase:
                continue
            t = min(max(e.t, start), end)
            out.append((start, t, phase))  # possibly empty: a robot can leave a phase on the step it entered
            start, phase = t, new
        out.append((start, max(end, start), phase))
        return out

    def _flood_true_time(self):
        """A broadcast's true send time from its stamp: through the scenario's clock model of its sender
        (reading noise aside); without a scenario, the stamp itself."""
        if self.scenario is None:
            return lambda robot, stamp: stamp
        clocks = clock_models(self.scenario.clocks, self.scenario.robots.count, self.scenario.run.seed)
        return lambda robot, stamp: clocks[robot].true_at(stamp) if 0 <= robot < len(clocks) else stamp


def read_run(path: str | Path, *, check_crcs: bool = True) -> RunLog:
    """Read a run's MCAP file, whatever state it is in; ``damage`` says what could not be read.

    Raises LogReadError for a file that is not a run's log at all."""
    builder = RunLogBuilder()
    seen: list[LogFile] = []

    def take(message: RawMessage, log: LogFile) -> None:
        if not seen:  # the scenario and attachments come before the first message
            builder.metadata(log)
            seen.append(log)
        builder.raw(message)

    log = scan_log(path, take, check_crcs=check_crcs)
    builder.metadata(log)  # what came after the first message, and the damage found since
    if builder.scenario is None:
        raise LogReadError(f"{path}: expected a rac run log, got one without a readable scenario "
                           f"({log.damage.describe()})")
    return builder.finish()
