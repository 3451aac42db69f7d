"""The columns a run's log is read into: one table per kind of record, filled one record at a time and
turned into numpy arrays at the end, so reading a log keeps only what the analysis uses.

Times: ``log_time`` is the recorder's receive time (Unix ns); ``t`` is true (simulated) time in seconds.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from protocol.records import FaultBatch, FloodMsg, Observation, RobotStateMsg, TruthMsg
from protocol.wire import PHASES


def _grow(rows: list[np.ndarray], width: int) -> np.ndarray:
    """Stack (k,) rows that may be shorter than ``width`` (a sample naming fewer robots), padding with NaN."""
    out = np.full((len(rows), width), np.nan)
    for k, row in enumerate(rows):
        out[k, :min(width, len(row))] = row[:width]
    return out


@dataclass
class TruthSeries:
    """The world's ground-truth samples as arrays: (T,) or (T, n)."""

    t: np.ndarray
    cost: np.ndarray
    cost_model: np.ndarray
    lyapunov: np.ndarray
    positions: np.ndarray  # (T, n, 2)
    centroid_error: np.ndarray
    consensus: np.ndarray
    param_error: np.ndarray
    bound: np.ndarray
    min_eig_sum: np.ndarray
    errors: dict[str, np.ndarray]  # (T, n) each: linf, l2, linf_opt, l2_opt
    modes: np.ndarray  # (T, n), -1 unknown
    alive: np.ndarray  # (T, n) bool
    missed_ticks: np.ndarray
    converged: np.ndarray  # (T,) bool

    @classmethod
    def of(cls, samples: list[TruthMsg], n: int) -> TruthSeries:
        def scalar(name: str) -> np.ndarray:
            return np.array([np.nan if getattr(s, name) is None else getattr(s, name) for s in samples], dtype=float)

        positions = np.full((len(samples), n, 2), np.nan)
        for k, s in enumerate(samples):
            positions[k, :min(n, len(s.positions))] = s.positions[:n]
        modes = _grow([s.modes.astype(float) for s in samples], n)
        alive = np.ones((len(samples), n), dtype=bool)  # a robot the sample does not mention counts as alive
        for k, s in enumerate(samples):
            alive[k, :min(n, len(s.alive))] = s.alive[:n]
        return cls(t=scalar("t"), cost=scalar("cost"), cost_model=scalar("cost_model"), lyapunov=scalar("lyapunov"),
                   positions=positions, centroid_error=_grow([s.centroid_error for s in samples], n),
                   consensus=scalar("consensus"), param_error=_grow([s.param_error for s in samples], n),
                   bound=scalar("bound"), min_eig_sum=scalar("min_eig_sum"),
                   errors={k: _grow([getattr(s.errors, k) for s in samples], n) for k in ("linf", "l2", "linf_opt",
                                                                                         "l2_opt")},
                   modes=np.nan_to_num(modes, nan=-1).astype(int), alive=alive, missed_ticks=scalar("missed_ticks"),
                   converged=np.array([s.converged for s in samples], dtype=bool))


class _Columns:
    """Rows of scalars appended one by one; arrays at the end."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.rows: list[tuple] = []

    def add(self, *values: float | int) -> None:
        self.rows.append(values)

    def arrays(self, dtypes: dict[str, type]) -> dict[str, np.ndarray]:
        if not self.rows:
            return {name: np.zeros(0, dtype=dtypes.get(name, float)) for name in self.names}
        columns = list(zip(*self.rows))
        return {name: np.array(col, dtype=dtypes.get(name, float)) for name, col in zip(self.names, columns)}


@dataclass(frozen=True)
class StateTable:
    """Every robot state message's small fields (S,), in log order (a_hat is kept only at the end)."""

    robot: np.ndarray
    tick: np.ndarray
    seq: np.ndarray
    stamp: np.ndarray  # the robot's own clock, seconds since the start
    log_time: np.ndarray  # Unix ns
    publish_time: np.ndarray  # Unix ns
    mode: np.ndarray
    phase: np.ndarray  # index into PHASES
    position: np.ndarray  # (S, 2)
    centroid: np.ndarray  # (S, 2)
    lam_max: np.ndarray
    lam_min: np.ndarray
    beta_norm: np.ndarray

    def of(self, robot: int) -> np.ndarray:
        """(S,) bool: the states of one robot."""
        return self.robot == robot


class StateColumns:
    NAMES = ("robot", "tick", "seq", "stamp", "log_time", "publish_time", "mode", "phase", "x", "y", "cx", "cy",
             "lam_max", "lam_min", "beta_norm")
    INTS = {"robot": np.int32, "tick": np.int64, "seq": np.int64, "log_time": np.int64, "publish_time": np.int64,
            "mode": np.int8, "phase": np.int8}

    def __init__(self) -> None:
        self.columns = _Columns(self.NAMES)

    def add(self, msg: RobotStateMsg, log_time: int, publish_time: int) -> None:
        self.columns.add(msg.robot, msg.tick, msg.seq, msg.stamp, log_time, publish_time, msg.mode,
                         PHASES.index(msg.phase), msg.position[0], msg.position[1], msg.centroid[0], msg.centroid[1],
                         msg.lam_max, msg.lam_min, msg.beta_norm)

    def table(self) -> StateTable:
        a = self.columns.arrays(self.INTS)
        return StateTable(robot=a["robot"], tick=a["tick"], seq=a["seq"], stamp=a["stamp"], log_time=a["log_time"],
                          publish_time=a["publish_time"], mode=a["mode"], phase=a["phase"],
                          position=np.column_stack([a["x"], a["y"]]) if a["x"].size else np.zeros((0, 2)),
                          centroid=np.column_stack([a["cx"], a["cy"]]) if a["cx"].size else np.zeros((0, 2)),
                          lam_max=a["lam_max"], lam_min=a["lam_min"], beta_norm=a["beta_norm"])


@dataclass(frozen=True)
class FloodTable:
    """Every Algorithm 2 broadcast (F,): who, when by its clock and at the recorder, and its tuple (F, n)."""

    robot: np.ndarray
    seq: np.ndarray
    stamp: np.ndarray  # the sender's clock (s since the start)
    log_time: np.ndarray  # Unix ns
    modes: np.ndarray  # (F, n) int8
    t: np.ndarray  # true send time (s): the stamp through the scenario's clock model of the sender


class FloodColumns:
    def __init__(self) -> None:
        self.columns = _Columns(("robot", "seq", "stamp", "log_time"))
        self.modes: list[tuple[int, ...]] = []

    def add(self, msg: FloodMsg, log_time: int) -> None:
        self.columns.add(msg.robot, msg.seq, msg.stamp, log_time)
        self.modes.append(msg.modes)

    def table(self, n: int, true_time) -> FloodTable:
        a = self.columns.arrays({"robot": np.int32, "seq": np.int64, "log_time": np.int64})
        modes = np.full((len(self.modes), n), -1, dtype=np.int8)
        for k, m in enumerate(self.modes):
            modes[k, :min(n, len(m))] = m[:n]
        t = np.array([true_time(int(r), float(s)) for r, s in zip(a["robot"], a["stamp"])], dtype=float)
        return FloodTable(robot=a["robot"], seq=a["seq"], stamp=a["stamp"], log_time=a["log_time"], modes=modes, t=t)


@dataclass(frozen=True)
class FaultTable:
    """Network fault decisions (F,), as the receivers logged them on ``/faults/<receiver>``, in log order."""

    t: np.ndarray  # true time of the decision (s)
    kind: np.ndarray  # str: the message kind (flood, state)
    sender: np.ndarray
    receiver: np.ndarray
    seq: np.ndarray  # the sender's sequence number
    reason: np.ndarray  # str: deliver, delay, duplicate, loss, burst-loss, partition, collision
    copies: np.ndarray  # copies delivered (0: lost)

    @property
    def lost(self) -> np.ndarray:
        """(F,) bool: the message never reached the receiver."""
        return self.copies == 0

    def __len__(self) -> int:
        return int(self.t.size)


class FaultColumns:
    def __init__(self) -> None:
        self.columns = _Columns(("t", "kind", "sender", "receiver", "seq", "reason", "copies"))

    def add(self, batch: FaultBatch) -> None:
        for d in batch.decisions:
            self.columns.add(d.t, d.kind, d.sender, d.receiver, d.seq, d.reason, len(d.delays))

    def table(self) -> FaultTable:
        a = self.columns.arrays({"kind": str, "reason": str, "sender": np.int32, "receiver": np.int32,
                                 "seq": np.int64, "copies": np.int32})
        return FaultTable(**a)


@dataclass(frozen=True)
class Trajectories:
    """Where the world said each robot was, tick by tick (from its observations)."""

    tick: np.ndarray  # (T,) int
    t: np.ndarray  # (T,) world time of the tick (s)
    positions: np.ndarray  # (T, n, 2), NaN where a robot got no observation that tick


class ObservationColumns:
    """Positions per tick, and each robot's neighbours as change points (they change rarely)."""

    def __init__(self) -> None:
        self.positions: dict[int, dict[int, tuple[float, float]]] = {}
        self.stamps: dict[int, float] = {}
        self.neighbour_ticks: dict[int, list[int]] = {}
        self.neighbour_sets: dict[int, list[tuple[int, ...]]] = {}

    def add(self, obs: Observation) -> None:
        self.positions.setdefault(obs.tick, {})[obs.robot] = (float(obs.position[0]), float(obs.position[1]))
        self.stamps[obs.tick] = obs.stamp
        ticks = self.neighbour_ticks.setdefault(obs.robot, [])
        sets = self.neighbour_sets.setdefault(obs.robot, [])
        at = bisect.bisect_right(ticks, obs.tick)  # observations come in tick order but for rare reorderings
        if at and sets[at - 1] == obs.neighbours:
            return  # no change since the change point before it
        ticks.insert(at, obs.tick)
        sets.insert(at, obs.neighbours)

    def neighbours_at(self, robot: int, tick: int) -> tuple[int, ...] | None:
        """The neighbours robot was told at ``tick`` (None before its first observation)."""
        ticks = self.neighbour_ticks.get(robot)
        if not ticks:
            return None
        at = bisect.bisect_right(ticks, tick)
        return self.neighbour_sets[robot][at - 1] if at else None

    def last_tick(self, robot: int) -> int:
        ticks = self.neighbour_ticks.get(robot)
        return ticks[-1] if ticks else -1

    def trajectories(self, n: int) -> Trajectories:
        ticks = np.array(sorted(self.positions), dtype=int)
        positions = np.full((ticks.size, n, 2), np.nan)
        for j, tick in enumerate(ticks):
            for i, p in self.positions[int(tick)].items():
                if i < n:
                    positions[j, i] = p
        t = np.array([self.stamps[int(k)] for k in ticks], dtype=float)
        return Trajectories(tick=ticks, t=t, positions=positions)


@dataclass
class NeighbourCheck:
    """Every state's ``used`` against the neighbours its robot was told for that tick, as the log streams
    by: states whose observation is not yet in are held until it is (or the end)."""

    checked: int = 0
    violations: list[dict] = field(default_factory=list)
    count: int = 0  # violations (only the first ones are kept whole)
    pending: list[tuple[int, int, tuple[int, ...]]] = field(default_factory=list)

    def add(self, msg: RobotStateMsg, observations: ObservationColumns) -> None:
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

