"""What crosses the wire: one typed record per payload kind (``protocol.log_records`` has the log's own).

Every payload a process sends or receives is one of the records below (``protocol.keys.TOPICS`` says
which key carries which); ``protocol.wire`` decodes and encodes them, and ``protocol.schema`` writes
their JSON Schemas.
"""

from __future__ import annotations

import functools
from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np

from protocol.errors import WireError
from protocol.wire import (
    F64,
    Limits,
    Magnitude,
    ModeName,
    ModeValue,
    Phase,
    Point2,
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
    samples: Samples  # x, y, phi along the path of the last tick, ending at ``position``: (k, 3) in memory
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


class StateReport(Record):
    """What every algorithm's state message says, on robot/<i>/state (to its neighbours and the world): the
    world judges convergence and the log tools draw and check a run from these fields alone. An algorithm's
    own state record adds its fields to these (docs/algorithms.md); ``RobotStateMsg`` has the same ones."""

    KIND: ClassVar[str] = "state"
    robot: RobotId
    seq: Seq
    stamp: Seconds  # the robot's own clock
    tick: Tick  # the observation this state answers
    position: Vec2
    mode: ModeValue  # Algorithm 1's mode, or the one an algorithm without modes is in (cover: 2)
    phase: Phase
    used: tuple[RobotId, ...]  # neighbours whose messages entered this step
    centroid: Vec2  # its estimated centroid C_hat_i (where it drives once it covers)

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "state.robot")
        limits.point(self.position, "state.position")
        limits.point(self.centroid, "state.centroid")
        limits.robots(self.used, "state.used")


STATE_FIELDS: tuple[str, ...] = tuple(StateReport.__struct_fields__)


class CoverageStateMsg(StateReport):
    """The state message of an algorithm with nothing of its own to tell its neighbours: the common fields."""

    SCHEMA: ClassVar[str] = "rac.CoverageState"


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


class EventMsg(Record, tag_field="kind"):
    """Robot -> log: something worth a line in the record. The ``kind`` field names the kind."""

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


ERROR_NAMES = ("linf", "l2", "linf_opt", "l2_opt")


class ErrorSet(msgspec.Struct, frozen=True, eq=False):
    """Per robot (n,): L-infinity and L2 of phi_hat - phi, and of phi_hat - K^T a (NaN unknown). In memory
    only: on the wire each robot's figures are fields of its ``RobotTruth``."""

    linf: np.ndarray
    l2: np.ndarray
    linf_opt: np.ndarray
    l2_opt: np.ndarray


class RobotTruth(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """One robot in a ground-truth sample; a figure not known yet (before its first state) is left out."""

    id: RobotId
    alive: bool
    mode: Annotated[int, msgspec.Meta(ge=-1, le=2)]  # -1 unknown
    position: Point2 = None
    centroid_error: Magnitude = None  # |p_i - C_hat_i|
    param_error: Magnitude = None  # |a_hat_i - a|
    linf: Magnitude = None  # max |phi_hat_i - phi|
    l2: Magnitude = None
    linf_opt: Magnitude = None  # max |phi_hat_i - K^T a|
    l2_opt: Magnitude = None


class TruthMsg(Record, dict=True):
    """World -> log: one ground-truth sample of the run. On the wire, one ``RobotTruth`` per robot, in id
    order (a Foxglove message path: ``/world/truth.robots[3].centroid_error``); in memory also the per-robot
    figures as (n,) arrays, NaN where unknown (``positions``, ``centroid_error``, ``errors.l2``, ...).
    Build one with ``TruthMsg.of``."""

    SCHEMA: ClassVar[str] = "rac.Truth"
    KIND: ClassVar[str] = "truth"
    LARGE: ClassVar[bool] = True  # n robots' figures
    t: Seconds
    tick: Tick
    robots: tuple[RobotTruth, ...]
    converged: bool
    missed_ticks: Annotated[int, msgspec.Meta(ge=0)]
    cost: float = None  # H under the true phi
    cost_model: float = None  # H under K^T a, the one the Lyapunov function is exact for
    lyapunov: float = None  # eq 18 with H under K^T a
    consensus: Magnitude = None  # max |a_i - a_j|
    bound: float = None  # right side of (17)
    min_eig_sum: float = None  # min eig(sum Lambda_j)

    @classmethod
    def of(
        cls,
        *,
        positions: np.ndarray,
        centroid_error: np.ndarray,
        param_error: np.ndarray,
        errors: ErrorSet,
        modes: np.ndarray,
        alive: np.ndarray,
        **scalars: object,
    ) -> TruthMsg:
        """A sample from per-robot (n,) arrays (positions (n, 2)), NaN where unknown, and the scalar fields."""
        columns = {"centroid_error": centroid_error, "param_error": param_error}
        columns |= {name: getattr(errors, name) for name in ERROR_NAMES}
        rows = {name: np.asarray(v, dtype=float).tolist() for name, v in columns.items()}
        points = np.asarray(positions, dtype=float).tolist()
        robots = []
        for i, (x, y) in enumerate(points):
            known = {name: float(v[i]) for name, v in rows.items() if np.isfinite(v[i])}
            position = Point2(x, y) if np.isfinite(x) and np.isfinite(y) else None
            robots.append(RobotTruth(id=i, alive=bool(alive[i]), mode=int(modes[i]), position=position, **known))
        return cls(robots=tuple(robots), **scalars)

    def with_robot(self, i: int, **changes: object) -> TruthMsg:
        """This sample with robot ``i``'s figures changed (``mode=1``, ``centroid_error=0.2``)."""
        robots = list(self.robots)
        robots[i] = msgspec.structs.replace(robots[i], **changes)
        return msgspec.structs.replace(self, robots=tuple(robots))

    def _column(self, name: str) -> np.ndarray:
        return np.array([getattr(r, name) for r in self.robots], dtype=float)  # None: NaN

    @functools.cached_property
    def positions(self) -> np.ndarray:
        """(n, 2), NaN where unknown."""
        out = np.full((len(self.robots), 2), np.nan)
        for i, r in enumerate(self.robots):
            if r.position is not None:
                out[i] = (r.position.x, r.position.y)
        return out

    @functools.cached_property
    def centroid_error(self) -> np.ndarray:
        return self._column("centroid_error")

    @functools.cached_property
    def param_error(self) -> np.ndarray:
        return self._column("param_error")

    @functools.cached_property
    def errors(self) -> ErrorSet:
        return ErrorSet(**{name: self._column(name) for name in ERROR_NAMES})

    @functools.cached_property
    def modes(self) -> np.ndarray:
        return np.array([r.mode for r in self.robots], dtype=np.int64)

    @functools.cached_property
    def alive(self) -> np.ndarray:
        return np.array([r.alive for r in self.robots], dtype=bool)

    def check(self, limits: Limits) -> None:
        limits.count(self.robots, "truth.robots")
        for k, r in enumerate(self.robots):
            if r.id != k:
                raise WireError(f"truth.robots[{k}].id: expected {k} (one entry per robot, in id order), got {r.id}")


class WorldSummary(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True, omit_defaults=True):
    """The world's figures at the end of a run."""

    outcome: ShortText
    t: Seconds
    ticks: Tick
    missed_ticks: Annotated[int, msgspec.Meta(ge=0)]
    worst_lateness_s: float
    zeroed_commands: Annotated[int, msgspec.Meta(ge=0)]
    received: dict[ShortText, Annotated[int, msgspec.Meta(ge=0)]]
    alive: Annotated[int, msgspec.Meta(ge=0)]
    cost: float = None  # None: unknown, left out
    cost_ratio: float = None
    l2: float = None
    consensus: float = None
    max_centroid_error: float = None


WorldStatus = Literal["waiting", "running", "done", "failed"]


class StatusMsg(Record):
    """World -> everyone: its lifecycle. ``done`` and ``failed`` are final and carry the summary."""

    SCHEMA: ClassVar[str] = "rac.Status"
    KIND: ClassVar[str] = "status"
    status: WorldStatus
    t: Seconds
    expect: RobotId = None  # waiting: how many robots
    start_unix_ns: UnixNs = None  # running
    reason: ShortText = None  # done, failed: the outcome
    summary: WorldSummary = None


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


class FaultDecision(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the fault layer did to one message at one receiver."""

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
    pid: Annotated[int, msgspec.Meta(ge=0)] = None

    def check(self, limits: Limits) -> None:
        limits.robot(self.robot, "process fault.robot")
