"""Collecting a run's records as they stream by, into the columns a ``RunLog`` is made of.

A ``Collector`` takes records one at a time, from either runtime: from a log (``raw``: a message as
stored, decoded with its topic's record, leanly for the busiest kinds unless ``strict``; one that does
not decode is counted, not read) or from a lockstep run (``add``: a record as it is). What it keeps is
what the analysis uses, in compact columns (``world.analysis.tables``): each robot's first and last
state whole, every state's small fields, positions by tick, truth samples, events, floods and fault
decisions; no payload is held but the first and last state of each robot.
"""

from __future__ import annotations

import io
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.plugins import algorithm_of, topics
from protocol import foxglove
from protocol.config import scenario_from_dict
from protocol.errors import ConfigError, LogReadError, WireError
from protocol.keys import REJECTED_TOPIC, TOPICS, Topic, decode_topic, topic_of
from protocol.log_records import (
    BasisInfo,
    RunContext,
)
from protocol.reading import Damage, LogFile, RawMessage
from protocol.recording import SequenceTracker
from protocol.records import (
    CommandMsg,
    EventMsg,
    FaultBatch,
    FloodMsg,
    Observation,
    ProcessFaultMsg,
    RobotEvent,
    RobotStateMsg,
    StartMsg,
    StateReport,
    StatusMsg,
    TruthMsg,
)
from protocol.scenario import Scenario
from protocol.wire import Limits, decode
from world.analysis.lean import LEAN, decode_lean
from world.analysis.tables import (
    CommandColumns,
    FaultColumns,
    FloodColumns,
    ObservationColumns,
    StateColumns,
    TruthColumns,
)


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


class _StateEnds:
    """Each robot's first state (in log order) and its last (by sequence number, a restart's zero
    included): records, or payloads that are decoded whole at the end."""

    def __init__(self) -> None:
        self.first: dict[int, Any] = {}
        self.last: dict[int, tuple[int, Any]] = {}

    def see(self, robot: int, seq: int, item: Any) -> None:
        if robot not in self.first:
            self.first[robot] = item
        previous = self.last.get(robot)
        if previous is None or seq >= previous[0] or seq == 0:
            self.last[robot] = (seq, item)

    def records(
        self, limits: Limits, damage: Damage, run_topics: tuple[Topic, ...] = TOPICS
    ) -> tuple[dict[int, Any], dict[int, Any]]:
        decoded: dict[int, Any] = {}

        def whole(robot: int, item: Any) -> Any:
            if not isinstance(item, bytes):
                return item
            if id(item) not in decoded:
                topic = f"/robot/{robot}/state"
                try:
                    decoded[id(item)] = decode_topic(topic, item, limits, run_topics)
                except WireError as exc:
                    damage.note_undecodable(topic, str(exc))
                    decoded[id(item)] = None
            return decoded[id(item)]

        first = {i: whole(i, item) for i, item in self.first.items()}
        last = {i: whole(i, item) for i, (_seq, item) in self.last.items()}
        return {i: r for i, r in first.items() if r is not None}, {i: r for i, r in last.items() if r is not None}


@dataclass
class _Route:
    """What the builder knows of one topic: its traffic, its record kind and the id it names."""

    stats: ChannelStats
    kind: Any = None  # None: not a topic of a run
    ident: int | None = None
    id_field: str | None = None
    lean: bool = False


class Collector:
    """Collects a run's records; a log sink (``add``) and the reader's consumer (``raw``).

    ``strict``: decode every payload whole; else states, observations and commands are read leanly
    (``world.analysis.lean``: every field the analysis reads, checked as strictly)."""

    def __init__(
        self, *, scenario: Scenario | None = None, context: RunContext | None = None, strict: bool = False
    ) -> None:
        self.file = LogFile(path=Path(""))
        self.scenario = scenario
        self.strict = strict
        self.basis = None if context is None else context.basis
        self.grids: dict[str, np.ndarray] = (
            {} if context is None else {"phi": context.phi.array, "phi_optimal": context.phi_optimal.array}
        )
        self.limits = Limits.of(scenario) if scenario is not None else Limits(n=10_000, m=-1)
        self.algorithm = None if scenario is None else algorithm_of(scenario)
        self.topics = TOPICS if self.algorithm is None else topics(self.algorithm)
        self.channels: dict[str, ChannelStats] = {}
        self.routes: dict[str, _Route] = {}
        self.sequences = SequenceTracker()
        self.truth = TruthColumns()
        self.last_truth: TruthMsg | None = None
        self.states = StateColumns()
        self.ends = _StateEnds()
        self.first_state: dict[int, Any] = {}  # filled by ``settle``: each robot's first and last state record
        self.last_state: dict[int, Any] = {}
        self.events: list[EventRecord] = []
        self.floods = FloodColumns()
        self.commands = CommandColumns()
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
        self.takers: dict[Any, Callable[[Any, int, int], None]] = {
            RobotStateMsg: self._state,
            Observation: self._observation,
            TruthMsg: self._truth,
            RobotEvent: self._event,
            FloodMsg: lambda r, log_time, _p: self.floods.add(r, log_time),
            CommandMsg: lambda r, log_time, _p: self.commands.add(r, log_time),
            FaultBatch: lambda r, _l, _p: self.faults.add(r),
            ProcessFaultMsg: lambda r, _l, _p: self.process_faults.append(r),
            foxglove.LogLine: self._log_line,
            StatusMsg: lambda r, _l, _p: self.statuses.append(r),
            StartMsg: self._start,
        }
        if self.algorithm is not None:
            self.takers[self.algorithm.state] = self._state

    # -- in

    def _route(self, topic: str, schema: str, log_time: int) -> _Route:
        route = self.routes.get(topic)
        if route is None:
            stats = self.channels[topic] = ChannelStats(topic=topic, schema=schema, first_ns=log_time, last_ns=log_time)
            route = self.routes[topic] = _Route(stats)
            found = topic_of(topic, self.topics)
            if found is not None:
                route.kind, route.ident, route.id_field = found[0].kind, found[1], found[0].id_field
                route.lean = route.kind in LEAN and not self.strict
        return route

    def raw(self, message: RawMessage) -> None:
        """A message as stored: decoded with its topic's record, or counted as undecodable."""
        topic, data, log_time = message.topic, message.data, message.log_time
        route = self._route(topic, message.schema, log_time)
        stats = route.stats
        stats.count += 1
        stats.bytes += len(data)
        if log_time < stats.first_ns:
            stats.first_ns = log_time
        elif log_time > stats.last_ns:
            stats.last_ns = log_time
        if topic == REJECTED_TOPIC:
            self.rejected += 1
            return
        self.sequences.see(topic, message.sequence)
        try:
            if route.kind is None:
                raise WireError(f"{topic}: not a topic of a run")
            record = decode_lean(route.kind, data, self.limits) if route.lean else decode(route.kind, data, self.limits)
            if route.id_field is not None and getattr(record, route.id_field) != route.ident:
                raise WireError(f"{topic}: the message claims {route.id_field} {getattr(record, route.id_field)}")
        except WireError as exc:
            self.file.damage.note_undecodable(topic, str(exc))
            return
        if route.lean and route.kind is RobotStateMsg:
            self.ends.see(record.robot, record.seq, data)  # decoded whole at the end
        self._take(route.kind, record, log_time, message.publish_time)

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        """A record of a run in progress (a lockstep run's): taken as it is."""
        stats = self._route(topic, "", log_time).stats
        stats.count += 1
        stats.first_ns, stats.last_ns = min(stats.first_ns, log_time), max(stats.last_ns, log_time)
        self.sequences.see(topic, sequence)
        self._take(RobotEvent if isinstance(record, EventMsg) else type(record), record, log_time, publish_time)

    def _take(self, kind: Any, record: Any, log_time: int, publish_time: int) -> None:
        self.records += 1
        robot = getattr(record, "robot", -1)
        if isinstance(robot, int) and robot > self.max_robot and kind is not ProcessFaultMsg:
            self.max_robot = robot
        taker = self.takers.get(kind)
        if taker is not None:
            taker(record, log_time, publish_time)

    def _state(self, record: Any, log_time: int, publish_time: int) -> None:
        if isinstance(record, RobotStateMsg | StateReport):  # a lean one's payload is kept by ``raw``
            self.ends.see(record.robot, record.seq, record)
        self.states.add(record, log_time, publish_time)
        self.neighbour_check.add(record, self.observations)

    def _observation(self, record: Any, _log_time: int, _publish_time: int) -> None:
        self.observations.add(record)

    def _truth(self, record: TruthMsg, _log_time: int, _publish_time: int) -> None:
        width = self.scenario.robots.count if self.scenario is not None else len(record.positions)
        self.truth.add(record, width)
        self.last_truth = record

    def _event(self, record: EventMsg, log_time: int, _publish_time: int) -> None:
        tick = getattr(record, "tick", None)
        dt = self.scenario.run.dt if self.scenario is not None else None
        t = tick * dt if tick is not None and dt is not None else math.nan
        self.events.append(EventRecord(t=t, log_time=log_time, event=record))

    def _log_line(self, record: foxglove.LogLine, _log_time: int, _publish_time: int) -> None:
        if len(self.world_log) < 10_000:
            self.world_log.append(record)

    def _start(self, record: StartMsg, _log_time: int, _publish_time: int) -> None:
        if self.start is None:
            self.start = record

    def settle(self) -> None:
        """The end of the records: judge the states still waiting for their observation, and decode each
        robot's first and last state whole."""
        self.neighbour_check.settle(self.observations)
        self.first_state, self.last_state = self.ends.records(self.limits, self.file.damage, self.topics)

    def _algorithm_of(self, scenario: Scenario) -> None:
        """The run's algorithm, which says what its state topics carry."""
        self.algorithm = readable_algorithm(scenario)
        self.topics = topics(self.algorithm)
        self.takers[self.algorithm.state] = self._state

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
            else:
                self._algorithm_of(self.scenario)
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


def readable_algorithm(scenario: Scenario):
    """The algorithm of a log's scenario. One not installed here is a LogReadError: its robots' records
    cannot be read."""
    try:
        return algorithm_of(scenario)
    except ConfigError as exc:
        raise LogReadError(f"the log's algorithm cannot be read here: {exc}") from None


def check_log_algorithm(log: LogFile) -> Scenario | None:
    """The scenario a probed log carries (None if it has none that parses: damage, said when the log is
    read); LogReadError if it names an algorithm not installed here."""
    toml = log.metadata.get("scenario", {}).get("toml")
    try:
        scenario = scenario_from_dict(tomllib.loads(toml)) if toml is not None else None
    except (tomllib.TOMLDecodeError, ConfigError, RecursionError):
        return None
    if scenario is not None:
        readable_algorithm(scenario)
    return scenario


@dataclass
class NeighbourCheck:
    """Every state's ``used`` against the neighbours its robot was told for that tick, as the log streams
    by: states whose observation is not yet in are held until it is (or the end)."""

    checked: int = 0
    violations: list[dict] = field(default_factory=list)
    count: int = 0  # violations (only the first ones are kept whole)
    pending: list[tuple[int, int, tuple[int, ...]]] = field(default_factory=list)

    def add(self, msg: StateReport, observations: ObservationColumns) -> None:
        if observations.last_tick(msg.robot) < msg.tick:
            self.pending.append((msg.robot, msg.tick, msg.used))
            if len(self.pending) > 10_000:  # observations never came: judge what we can, keep memory bounded
                self.settle(observations)
            return
        self._judge(msg.robot, msg.tick, msg.used, observations)

    def _judge(self, robot: int, tick: int, used: tuple[int, ...], observations: ObservationColumns) -> None:
        told = observations.neighbours_at(robot, tick)
        if told is None:
            return
        self.checked += 1
        extra = set(used) - set(told)
        if extra:
            self.count += 1
            if len(self.violations) < 100:
                self.violations.append({"robot": robot, "tick": tick, "used": sorted(extra)})

    def settle(self, observations: ObservationColumns) -> None:
        pending, self.pending = self.pending, []
        for robot, tick, used in pending:
            self._judge(robot, tick, used, observations)
