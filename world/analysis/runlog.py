"""A recorded run as records and arrays: the base of ``rac inspect``, ``rac plot`` and ``rac check``, and a
Python API for notebooks.

A ``RunLog`` is filled by a ``RunLogBuilder`` one record at a time, from either runtime: ``read_run``
streams an MCAP file through it (every payload decoded with its topic's decoder, leanly for robot
states, observations and commands unless ``strict``; one that does not decode is counted, not read),
and the lockstep runner can hand it its records directly (``RunLogBuilder`` is a log sink). Only what
the analysis uses is kept, in compact columns, so reading a log takes memory in proportion to the run's
length at a few percent of its bytes (``world.analysis.collect``).

>>> run = read_run("logs/<run-id>.mcap")                    # doctest: +SKIP
>>> run.damage.describe()                                    # doctest: +SKIP
'intact (85 chunks, CRCs checked)'
>>> t, cost = run.truth_series.t, run.truth_series.cost                    # (T,) ground truth  # doctest: +SKIP
>>> p = run.trajectories.positions                           # (ticks, n, 2)  # doctest: +SKIP
>>> s = run.state_table; s.tick[s.of(0)]                          # robot 0's states  # doctest: +SKIP
>>> phi_hat = run.phi_hat(0)                                 # (Ny, Nx) its final estimate  # doctest: +SKIP
>>> run.phase_intervals(0)                                   # [(start, end, phase), ...]  # doctest: +SKIP
>>> f = run.fault_table                                           # fault decisions as (F,) arrays  # doctest: +SKIP

Times: ``log_time`` is the recorder's receive time (Unix ns); ``run_time(log_time)`` converts it to run
seconds; events and observations carry their tick, and tick * dt is the true (world) time.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agents.algorithm import Algorithm
from agents.basis import GaussianBasis
from protocol.clock import clock_models
from protocol.errors import LogReadError, WireError
from protocol.log_records import (
    BasisInfo,
    RecorderSummary,
    SequenceCounts,
)
from protocol.reading import Damage, LogFile, RawMessage, scan_log
from protocol.records import (
    ModeEvent,
    PhaseEvent,
    StatusMsg,
    TourEvent,
    TruthMsg,
)
from protocol.wire import MODE_NAMES, decode
from world.analysis.collect import ChannelStats, Collector, EventRecord

if TYPE_CHECKING:
    import pandas as pd

from world.analysis.tables import CommandTable, FaultTable, FloodTable, StateTable, Trajectories, TruthSeries

log = logging.getLogger(__name__)

__all__ = [
    "MODE_NAMES",
    "ChannelStats",
    "EventRecord",
    "ModeChange",
    "RunLog",
    "RunLogBuilder",
    "read_run",
    "sender_of",
]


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


class RunLogBuilder(Collector):
    """Collects a run's records into a RunLog (see ``world.analysis.collect``)."""

    def finish(self) -> RunLog:
        self.settle()
        return RunLog(self)


class RunLog:
    """A recorded run (see the module's docstring): ``RunLog("logs/<run-id>.mcap")`` reads one, as
    ``read_run`` does."""

    def __init__(self, source: RunLogBuilder | str | Path, *, strict: bool = False) -> None:
        b = source if isinstance(source, RunLogBuilder) else _read(source, check_crcs=True, strict=strict)
        self.path = b.file.path
        self._plugin_failed: set[str] = set()
        self.file_bytes = b.file.file_bytes
        self.damage: Damage = b.file.damage
        self.metadata = b.file.metadata
        self.profile = b.file.profile
        self.writer = b.file.library  # "rac 0.2.0"
        self.log_format = b.file.log_format
        self.scenario = b.scenario
        self.algorithm: Algorithm | None = b.algorithm  # the run's, which says how to read its states
        self.basis: BasisInfo | None = b.basis
        self.grids = b.grids
        self.n = b.scenario.robots.count if b.scenario is not None else b.max_robot + 1
        self.channels = dict(sorted(b.channels.items()))
        self.sequences: SequenceCounts = b.sequences.counts()
        self.records = b.records
        self.rejected = b.rejected
        self.truth_series: TruthSeries = b.truth.series(self.n)
        self.last_truth: TruthMsg | None = b.last_truth
        self.state_table: StateTable = b.states.table()
        self.first_states = [b.first_state.get(i) for i in range(self.n)]
        self.final_states = [b.last_state.get(i) for i in range(self.n)]
        self.event_records = sorted(b.events, key=lambda e: (e.event.stamp, e.event.robot))
        self.start = b.start
        self.flood_table: FloodTable = b.floods.table(self.n, self._flood_true_time())
        self.trajectories: Trajectories = b.observations.trajectories(self.n)
        self._observations = b.observations
        self.neighbour_check = b.neighbour_check
        self.fault_table: FaultTable = b.faults.table()
        self.command_table: CommandTable = b.commands.table()
        self.process_faults = b.process_faults
        self.world_log = b.world_log
        self.statuses = b.statuses

    # -- as tidy DataFrames (world.analysis.frames: every column and unit)

    def states(self) -> pd.DataFrame:
        """Every robot state: robot, tick, t_s, position, centroid, mode, phase, ..."""
        from world.analysis import frames

        return frames.states(self)

    def commands(self) -> pd.DataFrame:
        """Every velocity command: robot, tick, t_s, vx, vy, ..."""
        from world.analysis import frames

        return frames.commands(self)

    def truth(self) -> pd.DataFrame:
        """The world's ground-truth series: t_s, cost, consensus, bound, ..."""
        from world.analysis import frames

        return frames.truth(self)

    def robot_truth(self) -> pd.DataFrame:
        """Each robot in each ground-truth sample: t_s, robot, centroid_error, l2, ..."""
        from world.analysis import frames

        return frames.robot_truth(self)

    def events(self) -> pd.DataFrame:
        """The robots' events: kind (mode, phase, tour, rejected, runtime) and their fields."""
        from world.analysis import frames

        return frames.events(self)

    def floods(self) -> pd.DataFrame:
        """Every Algorithm 2 broadcast: robot, t_s, round, least mode, ..."""
        from world.analysis import frames

        return frames.floods(self)

    def faults(self) -> pd.DataFrame:
        """Every fault decision: t_s, kind, sender, receiver, reason, lost, ..."""
        from world.analysis import frames

        return frames.faults(self)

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
        return basis.on_grid(
            np.asarray(a, dtype=float), basis.factor_x(np.asarray(b.grid_x)), basis.factor_y(np.asarray(b.grid_y))
        )

    def final_a_hat(self) -> np.ndarray:
        """(n, m) each robot's last parameter estimate a_hat (NaN rows for robots without a state, and for an
        algorithm without parameters in the paper's basis)."""
        out = np.full((self.n, self.m), np.nan)
        for i, state in enumerate(self.final_states):
            a = None if state is None or self.algorithm is None else self._of_plugin("basis_parameters", state)
            if a is not None and a.size == self.m:
                out[i] = a
        return out

    @cached_property
    def _guarded(self):
        from agents.guard import guard

        return guard(self.algorithm)

    def _of_plugin(self, method: str, *args):
        """What the log's algorithm says of a record, checked by the guard (an array of the interface's
        shape, or None), or None if it fails at it (a warning says so once)."""
        from agents.guard import AlgorithmFailure

        try:
            return getattr(self._guarded, method)(*args)
        except AlgorithmFailure as exc:
            if method not in self._plugin_failed:
                self._plugin_failed.add(method)
                log.warning("%s: %s", self.path, exc)
            return None

    def phi_hat(self, robot: int) -> np.ndarray | None:
        """Robot ``robot``'s last estimate phi_hat on the integration grid, (Ny, Nx): K^T a_hat, or what its
        algorithm's state record describes (``Algorithm.estimate``)."""
        state = self.final_states[robot] if 0 <= robot < self.n else None
        if state is None or self.algorithm is None:
            return None
        a = self._of_plugin("basis_parameters", state)
        if a is not None:
            return self.evaluate_basis(a)
        if self.basis is None or self._reader is None:
            return None
        xs, ys = np.asarray(self.basis.grid_x), np.asarray(self.basis.grid_y)
        return self._of_plugin("estimate", self._reader, state, xs, ys)

    def has_estimate(self, robot: int) -> bool:
        """Whether robot ``robot``'s last state describes an estimate of phi."""
        return self.phi_hat(robot) is not None

    @cached_property
    def _reader(self):
        """The algorithm's configuration of robot 0, to read its state records with (None if it cannot be made)."""
        if self.algorithm is None or self.scenario is None or self.algorithm.needs_truth:
            return None
        from agents.algorithm import RobotSetup
        from agents.geometry import make_geometry
        from agents.plugins import params_of

        try:
            return self.algorithm.configure(
                RobotSetup(0, self.scenario, make_geometry(self.scenario)), params_of(self.scenario)
            )
        except Exception:  # noqa: BLE001 (a plugin's bug: the log is read without its estimates)
            return None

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
            at = float(self.run_time(last)) if last is not None else math.nan
            end = f"messages end at run time {at:.2f} s" if math.isfinite(at) else "no message is left"
            out.append(f"everything recorded after the last complete chunk ({end})")
        for name, what in (
            ("run", "the run metadata"),
            ("scenario", "the scenario"),
            ("stop", "the stop record"),
            ("recorder", "the recorder's summary (gaps are recomputed from the records)"),
        ):
            if name not in self.metadata:
                out.append(what)
        for name, present in (
            ("phi.npy", "phi" in self.grids),
            ("phi_optimal.npy", "phi_optimal" in self.grids),
            ("basis.json", self.basis is not None),
        ):
            if not present:
                out.append(f"attachment {name}")
        if self.final_status is None:
            out.append("the world's final status")
        if self.last_truth is None:
            out.append("ground-truth samples")
        return out

    # -- what the robots did

    def events_of(self, robot: int) -> list[EventRecord]:
        return [e for e in self.event_records if e.event.robot == robot]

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


def read_run(path: str | Path, *, check_crcs: bool = True, strict: bool = False) -> RunLog:
    """Read a run's MCAP file, whatever state it is in; ``damage`` says what could not be read.

    One pass, in bounded memory but for the columns (see ``world.analysis.tables``). ``strict``: decode
    every payload whole (slower); else robot states, observations and commands are read leanly
    (``world.analysis.lean``). Raises LogReadError for a file that is not a run's log at all."""
    return RunLog(_read(path, check_crcs=check_crcs, strict=strict))


def _read(path: str | Path, *, check_crcs: bool, strict: bool) -> RunLogBuilder:
    builder = RunLogBuilder(strict=strict)
    seen: list[LogFile] = []

    def take(message: RawMessage, log: LogFile) -> None:
        if not seen:  # the scenario and attachments come before the first message
            builder.metadata(log)
            seen.append(log)
        builder.raw(message)

    log = scan_log(path, take, check_crcs=check_crcs)
    builder.metadata(log)  # what came after the first message, and the damage found since
    if builder.scenario is None:
        raise LogReadError(
            f"{path}: expected a rac run log, got one without a readable scenario ({log.damage.describe()})"
        )
    builder.settle()
    return builder
