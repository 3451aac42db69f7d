"""What crosses the wire: one typed record per payload kind, and what the log keeps of its own.

Every payload a process sends or receives, and every payload the log holds, is one of the records below
(``protocol.keys.TOPICS`` says which key carries which); ``protocol.wire`` decodes and encodes them.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np
from msgspec.structs import force_setattr

from protocol.errors import WireError
from protocol.wire import (
    F64,
    FLOAT64,
    MAYBE_FLOATS,
    Flags,
    Ints,
    Limits,
    Magnitude,
    MaybeFloats,
    MaybePoints,
    ModeName,
    ModeValue,
    Phase,
    Points,
    Record,
    RobotId,
    Samples,
    Seconds,
    Seq,
    ShortText,
    Tick,
    UnixNs,
    Vec2,
    as_array,
    f64_from_bytes,
)

WORLD = -1
"""Sender id of the world process."""

# ----------------------------------------------------------------------------- robots


class Observation(Record):
    """World -> robot: where the robot is, what its sensor read along the way, who its neighbours are."""

    SCHEMA: ClassVar[str] = "rac.Observation"
    KIND: ClassVar[str] = "observation"
    robot: RobotId
    seq: Seq
    stamp: Seconds  # world (true) time of the tick
    tick: Tick
    position: Vec2
    samples: Samples  # x, y, phi along the path of the last tick, ending at ``position``
    neighbours: tuple[RobotId, ...]

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "observation.robot")
        limits.point(self.position, "observation.position")
        if not 1 <= len(self.samples) <= 64:
            raise WireError(f"observation.samples: expected 1 to 64 [x, y, phi] readings, got {len(self.samples)}")
        limits.points(self.samples[:, :2], "observation.samples")
        limits.robots(self.neighbours, "observation.neighbours")


class RobotStateMsg(Record):
    """Robot -> its neighbours and the world: position, parameters and diagnostics of one control step."""

    SCHEMA: ClassVar[str] = "rac.RobotState"
    KIND: ClassVar[str] = "state"
    robot: RobotId
    seq: Seq
    stamp: Seconds  # the robot's own clock
    tick: Tick  # the observation this state answers
    position: Vec2
    a_hat: F64  # (m,)
    mode: ModeValue
    phase: Phase
    used: tuple[RobotId, ...]  # neighbours whose states entered this step
    centroid: Vec2  # C_hat_i
    lam_max: Magnitude  # extreme eigenvalues of Lambda_i and |Lambda_i^-1/2 beta_i|, for bound (17)
    lam_min: Magnitude
    beta_norm: Magnitude
    mass: Magnitude

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "state.robot")
        limits.point(self.position, "state.position")
        limits.point(self.centroid, "state.centroid")
        limits.parameters(self.a_hat, "state.a_hat")
        limits.robots(self.used, "state.used")
        if self.lam_min <= 0 or self.lam_max < self.lam_min:
            raise WireError(
                f"state.lam_min: expected 0 < lam_min <= lam_max, got {self.lam_min:g} and {self.lam_max:g}"
            )


class FloodMsg(Record):
    """Robot -> neighbours, in its TDMA slot: its mode-estimate tuple (Algorithm 2)."""

    SCHEMA: ClassVar[str] = "rac.Flood"
    KIND: ClassVar[str] = "flood"
    robot: RobotId
    seq: Seq
    stamp: Seconds
    modes: tuple[ModeValue, ...]

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "flood.robot")
        limits.count(self.modes, "flood.modes")


class CommandMsg(Record):
    """Robot -> world: the velocity to hold from now on."""

    SCHEMA: ClassVar[str] = "rac.Command"
    KIND: ClassVar[str] = "command"
    robot: RobotId
    seq: Seq
    stamp: Seconds
    tick: Tick
    velocity: Vec2

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "command.robot")
        if float(np.abs(self.velocity).max()) > 1e6:
            raise WireError(f"command.velocity: expected components of at most 1e6, got {self.velocity.tolist()}")


class EventMsg(Record, tag_field="event"):
    """Robot -> log: something worth a line in the record. The ``event`` field names the kind."""

    SCHEMA: ClassVar[str] = "rac.Event"
    KIND: ClassVar[str] = "event"
    robot: RobotId
    seq: Seq
    stamp: Seconds

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "event.robot")


class ModeEvent(EventMsg, tag="mode"):
    """The robot's own mode moved forward (Algorithm 1), entering ``phase``."""

    tick: Tick
    mode: ModeName
    phase: Phase


class PhaseEvent(EventMsg, tag="phase"):
    """A phase change within a mode (the n T wait is over: the tour begins)."""

    tick: Tick
    phase: Phase


class TourEvent(EventMsg, tag="tour"):
    """The robot planned its TSP tour through its basis centres and waits n T before driving it."""

    tick: Tick
    waypoints: Points
    centres: tuple[Annotated[int, msgspec.Meta(ge=0)], ...]  # basis indices of the waypoints
    start: Vec2
    wait_until: Seconds  # its own clock
    modes: tuple[ModeValue, ...]  # its mode estimates when it planned

    def check(self, limits: Limits) -> None:
        super().check(limits)
        limits.points(self.waypoints, "tour.waypoints")
        limits.count(self.modes, "tour.modes")
        if len(self.centres) != len(self.waypoints) or (limits.m >= 0 and any(c >= limits.m for c in self.centres)):
            raise WireError(f"tour.centres: expected one basis index below {limits.m} per waypoint")


class RejectedEvent(EventMsg, tag="rejected"):
    """The robot rejected a message (first time, then every hundredth time, per reason)."""

    key: ShortText
    reason: ShortText
    count: Annotated[int, msgspec.Meta(ge=1)]


class RuntimeEvent(EventMsg, tag="runtime"):
    """The robot process's own cost, sent as it stops: CPU seconds of the whole process (all threads,
    Zenoh's included) before the run's clock started and after, and the CPU time of its control steps
    (``core.on_observation``, the algorithm's own work), so a log tells runtime cost from algorithm cost."""

    startup_cpu_s: Magnitude
    run_cpu_s: Magnitude
    steps: Annotated[int, msgspec.Meta(ge=0)]
    step_cpu_s: Magnitude  # the sum over the steps
    step_median_ms: Magnitude
    step_p90_ms: Magnitude
    received: Annotated[int, msgspec.Meta(ge=0)]  # payloads taken off the wire
    sent: Annotated[int, msgspec.Meta(ge=0)]
    peak_rss_mb: Magnitude


RobotEvent = ModeEvent | PhaseEvent | TourEvent | RejectedEvent | RuntimeEvent


# ----------------------------------------------------------------------------- the world


class ErrorSet(msgspec.Struct, frozen=True, forbid_unknown_fields=True, eq=False):
    """Per robot (n,): L-infinity and L2 of phi_hat - phi, and of phi_hat - K^T a (NaN unknown)."""

    linf: MaybeFloats
    l2: MaybeFloats
    linf_opt: MaybeFloats
    l2_opt: MaybeFloats

    def __post_init__(self) -> None:
        for name in ("linf", "l2", "linf_opt", "l2_opt"):
            force_setattr(self, name, as_array(MAYBE_FLOATS, getattr(self, name), f"errors.{name}"))


class TruthMsg(Record):
    """World -> log: one ground-truth sample of the run (per-robot arrays are (n,), NaN where unknown)."""

    SCHEMA: ClassVar[str] = "rac.Truth"
    KIND: ClassVar[str] = "truth"
    LARGE: ClassVar[bool] = True  # n robots' figures
    t: Seconds
    tick: Tick
    positions: MaybePoints  # (n, 2)
    cost: float | None  # H under the true phi
    cost_model: float | None  # H under K^T a, the one the Lyapunov function is exact for
    lyapunov: float | None  # eq 18 with H under K^T a
    centroid_error: MaybeFloats  # |p_i - C_hat_i|
    consensus: float | None  # max |a_i - a_j|
    param_error: MaybeFloats  # |a_hat_i - a|
    bound: float | None  # right side of (17)
    min_eig_sum: float | None  # min eig(sum Lambda_j)
    errors: ErrorSet
    modes: Ints  # (n,) -1 unknown
    alive: Flags  # (n,)
    converged: bool = False
    missed_ticks: Annotated[int, msgspec.Meta(ge=0)] = 0

    def check(self, limits: Limits) -> None:
        for name in ("positions", "centroid_error", "param_error"):
            limits.count(getattr(self, name), f"truth.{name}")
        for name in ("linf", "l2", "linf_opt", "l2_opt"):
            limits.count(getattr(self.errors, name), f"truth.errors.{name}")
        limits.count(self.modes, "truth.modes")
        limits.count(self.alive, "truth.alive")
        if self.modes.size and (self.modes.min() < -1 or self.modes.max() > 2):
            raise WireError(f"truth.modes: expected modes in [-1, 2], got {self.modes.tolist()}")


class WorldSummary(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The world's figures at the end of a run."""

    outcome: ShortText
    t: Seconds
    ticks: Tick
    missed_ticks: Annotated[int, msgspec.Meta(ge=0)]
    worst_lateness_s: float
    zeroed_commands: Annotated[int, msgspec.Meta(ge=0)]
    received: dict[ShortText, Annotated[int, msgspec.Meta(ge=0)]]
    alive: Annotated[int, msgspec.Meta(ge=0)]
    cost: float | None = None
    cost_ratio: float | None = None
    l2: float | None = None
    consensus: float | None = None
    max_centroid_error: float | None = None


WorldStatus = Literal["waiting", "running", "done", "failed"]


class StatusMsg(Record):
    """World -> everyone: its lifecycle. ``done`` and ``failed`` are final and carry the summary."""

    SCHEMA: ClassVar[str] = "rac.Status"
    KIND: ClassVar[str] = "status"
    status: WorldStatus
    t: Seconds
    expect: RobotId | None = None  # waiting: how many robots
    start_unix_ns: UnixNs | None = None  # running
    reason: ShortText | None = None  # done, failed: the outcome
    summary: WorldSummary | None = None


class StartMsg(Record):
    """World -> everyone: true time 0 of the run is ``start_unix_ns``, and it runs ``speedup`` times the wall."""

    SCHEMA: ClassVar[str] = "rac.Start"
    KIND: ClassVar[str] = "start"
    start_unix_ns: UnixNs
    speedup: Annotated[float, msgspec.Meta(gt=0, le=100)]
    run_id: Annotated[str, msgspec.Meta(max_length=64)]


class StopMsg(Record):
    """Anyone -> everyone: the run is over."""

    SCHEMA: ClassVar[str] = "rac.Stop"
    KIND: ClassVar[str] = "stop"
    reason: ShortText


# ----------------------------------------------------------------------------- faults

FaultReason = Literal["deliver", "delay", "duplicate", "loss", "burst-loss", "partition", "collision"]
LOST_REASONS: tuple[str, ...] = ("loss", "burst-loss", "partition", "collision")
FaultKind = Literal["flood", "state"]


class FaultDecision(msgspec.Struct, frozen=True, array_like=True, forbid_unknown_fields=True):
    """What the fault layer did to one message at one receiver; on the wire
    [t, kind, sender, receiver, seq, reason, delays]."""

    t: Seconds  # true time of the decision
    kind: FaultKind
    sender: RobotId
    receiver: RobotId
    seq: Seq
    reason: FaultReason
    delays: tuple[Annotated[float, msgspec.Meta(ge=0, le=1e6)], ...]  # one per copy delivered (none: lost)

    @property
    def lost(self) -> bool:
        return not self.delays


class FaultBatch(Record):
    """Robot -> log: the fault decisions its receiver made since the last batch."""

    SCHEMA: ClassVar[str] = "rac.FaultDecisions"
    KIND: ClassVar[str] = "faults"
    LARGE: ClassVar[bool] = True  # a busy receiver's half second
    receiver: RobotId
    decisions: tuple[FaultDecision, ...]

    def check(self, limits: Limits) -> None:
        limits.robot(self.receiver, "faults.receiver")
        for k, d in enumerate(self.decisions):
            limits.robot(d.sender, f"faults.decisions[{k}].sender")
            if d.receiver != self.receiver:
                raise WireError(f"faults.decisions[{k}].receiver: expected {self.receiver}, got {d.receiver}")


ProcessFaultKind = Literal["pause", "resume", "crash", "restart"]


class ProcessFaultMsg(Record):
    """Launcher -> log: a robot process paused, resumed, crashed (SIGKILL) or restarted."""

    SCHEMA: ClassVar[str] = "rac.ProcessFault"
    KIND: ClassVar[str] = "process fault"
    kind: ProcessFaultKind
    robot: RobotId
    t: Seconds  # true time
    pid: Annotated[int, msgspec.Meta(ge=0)] | None = None

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "process fault.robot")


# ----------------------------------------------------------------------------- the log's own records


class GridF64(msgspec.Struct, frozen=True, forbid_unknown_fields=True, eq=False):
    """A (rows, cols) float64 grid (rows = y), flattened row-major."""

    rows: Annotated[int, msgspec.Meta(ge=0, le=4096)]
    cols: Annotated[int, msgspec.Meta(ge=0, le=4096)]
    data: F64

    def __post_init__(self) -> None:
        data = self.data
        if isinstance(data, bytes):  # decoded: base64 on the wire
            force_setattr(self, "data", f64_from_bytes(data, "grid.data"))
        else:
            force_setattr(self, "data", as_array(FLOAT64, np.asarray(data, dtype=float).ravel(), "grid.data"))
        if self.data.size != self.rows * self.cols:
            raise WireError(f"grid.data: expected {self.rows} x {self.cols} values, got {self.data.size}")

    @classmethod
    def of(cls, array: np.ndarray) -> GridF64:
        a = np.asarray(array, dtype=float)
        return cls(rows=a.shape[0], cols=a.shape[1], data=a.ravel())

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.data).reshape(self.rows, self.cols)


class BasisInfo(Record):
    """The basis (eq 4), the integration grid, Q and the optimal reconstruction: ``basis.json`` in the log."""

    SCHEMA: ClassVar[str] = "rac.BasisInfo"
    KIND: ClassVar[str] = "basis"
    LARGE: ClassVar[bool] = True
    cx: F64
    cy: F64
    sigma: Annotated[float, msgspec.Meta(gt=0)]
    scale: float
    grid_x: F64
    grid_y: F64
    region: Points
    a_optimal: F64
    phi_eps_max: Annotated[float, msgspec.Meta(ge=0)]
    optimal_l2: Annotated[float, msgspec.Meta(ge=0)]
    kmeans_cost: float | None = None
    kmeans_restarts: Annotated[int, msgspec.Meta(ge=1)] | None = None  # done ...
    kmeans_restarts_asked: Annotated[int, msgspec.Meta(ge=1)] | None = None  # ... of truth.kmeans_restarts

    @property
    def m(self) -> int:
        return self.cx.size * self.cy.size

    def check(self, limits: Limits) -> None:
        if self.a_optimal.size != self.m:
            raise WireError(f"basis.a_optimal: expected {self.m} values, got {self.a_optimal.size}")
        if len(self.region) < 3:
            raise WireError("basis.region: expected a polygon of 3 or more vertices")


class RunContext(Record):
    """World -> recorder (a queryable): what the log attaches, the true field and the basis."""

    SCHEMA: ClassVar[str] = "rac.RunContext"
    KIND: ClassVar[str] = "context"
    LARGE: ClassVar[bool] = True
    basis: BasisInfo
    phi: GridF64  # true phi on the integration grid
    phi_optimal: GridF64  # K^T a with the optimal a

    def check(self, limits: Limits) -> None:
        self.basis.check(limits)
        want = (self.basis.grid_y.size, self.basis.grid_x.size)
        for name in ("phi", "phi_optimal"):
            grid = getattr(self, name)
            if (grid.rows, grid.cols) != want:
                raise WireError(f"context.{name}: expected a {want[0]} x {want[1]} grid, got {grid.rows} x {grid.cols}")


class RejectedPayload(Record):
    """Recorder -> log: a payload it could not record on its topic, kept whole with the reason."""

    SCHEMA: ClassVar[str] = "rac.Rejected"
    KIND: ClassVar[str] = "rejected"
    LARGE: ClassVar[bool] = True
    key: Annotated[str, msgspec.Meta(max_length=4096)]
    reason: Annotated[str, msgspec.Meta(max_length=1000)]
    payload: bytes  # base64 on the wire
    seq: int | None = None
    stamp_ns: int | None = None


class SequenceCounts(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Per-topic sequence bookkeeping of a log: missing numbers, duplicates, reorderings, restarts."""

    last: dict[str, int] = {}  # the last sequence number seen per topic
    gaps: dict[str, int] = {}
    total_gaps: int = 0
    before_join: dict[str, int] = {}  # sent before the recorder subscribed: not a loss
    duplicates: dict[str, int] = {}
    reordered: dict[str, int] = {}
    restarts: dict[str, int] = {}


class RecorderSummary(Record):
    """The recorder's closing counts, in the log's ``recorder`` metadata and on ``recorder/status``."""

    SCHEMA: ClassVar[str] = "rac.RecorderSummary"
    KIND: ClassVar[str] = "recorder summary"
    status: Literal["recording", "finished", "failed"]
    messages: Annotated[int, msgspec.Meta(ge=0)] = 0
    bytes: Annotated[int, msgspec.Meta(ge=0)] = 0
    rejected: Annotated[int, msgspec.Meta(ge=0)] = 0
    per_topic: dict[str, int] = {}
    sequences: SequenceCounts = SequenceCounts()
    error: ShortText | None = None  # why it failed (a write error: ENOSPC, EIO, ...)
    flushed_until_ns: int | None = None  # log_time of the last message safely on disk
    path: Annotated[str, msgspec.Meta(max_length=4096)] | None = None
