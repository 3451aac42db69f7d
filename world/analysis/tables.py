"""The columns a run's log is read into: one table per kind of record, filled one record at a time and
turned into numpy arrays at the end, so reading a log keeps only what the analysis uses.

Rows are kept compact as they come: a column of scalars is an ``array.array`` (8 bytes a number, against
dozens for a Python object in a list), per-robot rows are 2-D numpy blocks, so what a log costs in memory
is a small fraction of its bytes (tests/world/analysis/test_log_memory.py holds it to that).

Times: ``log_time`` is the recorder's receive time (Unix ns); ``t`` is true (simulated) time in seconds.
"""

from __future__ import annotations

import bisect
import math
from array import array
from dataclasses import dataclass

import numpy as np

from protocol.records import CommandMsg, FaultBatch, FloodMsg, Observation, StateReport, TruthMsg
from protocol.wire import PHASES

BLOCK = 256  # per-robot rows per 2-D block
_CODES = {"i1": "b", "?": "b", "i4": "i", "i8": "q", "f8": "d", "2f8": "d"}  # 2f8: (x, y) pairs


class _Columns:
    """Rows of scalars appended one by one, each column an ``array.array`` (8 bytes a float, amortised
    growth); numpy arrays over the same memory at the end, so no copy is ever made of them."""

    def __init__(self, dtype: list[tuple[str, str]]) -> None:
        self.dtype = dict(dtype)
        self.columns = {name: array(_CODES[code]) for name, code in dtype}
        self.appends = [
            column.extend if self.dtype[name] == "2f8" else column.append for name, column in self.columns.items()
        ]

    def add(self, *values: float | int) -> None:
        for append, value in zip(self.appends, values):
            append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns as numpy arrays (views of the columns, which take no more rows)."""
        self.appends = []
        out = {}
        for name, column in self.columns.items():
            code = self.dtype[name]
            a = np.frombuffer(column, dtype=_CODES[code]) if len(column) else np.zeros(0, dtype=_CODES[code])
            out[name] = a.view(bool) if code == "?" else a.reshape(-1, 2) if code == "2f8" else a
        return out


class _Rows:
    """Per-robot rows of one width (a sample naming fewer robots is padded with ``fill``, more are cut),
    packed into 2-D blocks of ``dtype``."""

    def __init__(self, dtype: str, fill: float | int | bool, shape: tuple[int, ...] = ()) -> None:
        self.dtype, self.fill, self.shape = np.dtype(dtype), fill, shape
        self.width: int | None = None
        self.current: np.ndarray | None = None
        self.used = 0
        self.blocks: list[np.ndarray] = []

    def add(self, row: np.ndarray, width: int) -> None:
        if self.width is None:
            self.width = width
        if self.current is None or self.used == len(self.current):
            if self.current is not None:
                self.blocks.append(self.current)
            self.current = np.full((BLOCK, self.width, *self.shape), self.fill, dtype=self.dtype)
            self.used = 0
        k = min(self.width, len(row))
        self.current[self.used, :k] = row[:k]
        self.used += 1

    def array(self, width: int) -> np.ndarray:
        """(rows, width, *shape): padded with ``fill`` or cut to ``width``."""
        parts = self.blocks + ([self.current[: self.used]] if self.current is not None else [])
        self.blocks, self.current = [], None
        have = self.width or 0
        whole = np.concatenate(parts) if parts else np.zeros((0, have, *self.shape), dtype=self.dtype)
        if have == width:
            return whole
        out = np.full((len(whole), width, *self.shape), self.fill, dtype=self.dtype)
        out[:, : min(have, width)] = whole[:, :width]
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
        columns = TruthColumns()
        for s in samples:
            columns.add(s, n)
        return columns.series(n)


_ERRORS = ("linf", "l2", "linf_opt", "l2_opt")
_TRUTH_SCALARS = ("t", "cost", "cost_model", "lyapunov", "consensus", "bound", "min_eig_sum", "missed_ticks")


def _number(value: float | None) -> float:
    return np.nan if value is None else value


class TruthColumns:
    """Ground-truth samples as they come: scalars in columns, per-robot arrays in (T, n) blocks."""

    def __init__(self) -> None:
        self.scalars = _Columns([(name, "f8") for name in _TRUTH_SCALARS] + [("converged", "?")])
        self.positions = _Rows("f8", np.nan, (2,))
        self.per_robot = {name: _Rows("f8", np.nan) for name in ("centroid_error", "param_error", *_ERRORS)}
        self.modes = _Rows("i1", -1)
        self.alive = _Rows("?", True)  # a robot the sample does not mention counts as alive

    def add(self, s: TruthMsg, width: int) -> None:
        self.scalars.add(
            s.t,
            _number(s.cost),
            _number(s.cost_model),
            _number(s.lyapunov),
            _number(s.consensus),
            _number(s.bound),
            _number(s.min_eig_sum),
            s.missed_ticks,
            s.converged,
        )
        self.positions.add(s.positions, width)
        self.per_robot["centroid_error"].add(s.centroid_error, width)
        self.per_robot["param_error"].add(s.param_error, width)
        for name in _ERRORS:
            self.per_robot[name].add(getattr(s.errors, name), width)
        self.modes.add(np.clip(s.modes, -1, 2), width)
        self.alive.add(s.alive, width)

    def series(self, n: int) -> TruthSeries:
        a = self.scalars.arrays()
        rows = {name: r.array(n) for name, r in self.per_robot.items()}
        return TruthSeries(
            t=a["t"],
            cost=a["cost"],
            cost_model=a["cost_model"],
            lyapunov=a["lyapunov"],
            positions=self.positions.array(n),
            centroid_error=rows["centroid_error"],
            consensus=a["consensus"],
            param_error=rows["param_error"],
            bound=a["bound"],
            min_eig_sum=a["min_eig_sum"],
            errors={k: rows[k] for k in _ERRORS},
            modes=self.modes.array(n).astype(int),
            alive=self.alive.array(n),
            missed_ticks=a["missed_ticks"],
            converged=a["converged"],
        )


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
    DTYPE = [
        ("robot", "i4"),
        ("tick", "i8"),
        ("seq", "i8"),
        ("stamp", "f8"),
        ("log_time", "i8"),
        ("publish_time", "i8"),
        ("mode", "i1"),
        ("phase", "i1"),
        ("position", "2f8"),
        ("centroid", "2f8"),
        ("lam_max", "f8"),
        ("lam_min", "f8"),
        ("beta_norm", "f8"),
    ]
    PHASE = {name: k for k, name in enumerate(PHASES)}

    def __init__(self) -> None:
        self.columns = _Columns(self.DTYPE)

    def add(self, msg: StateReport, log_time: int, publish_time: int) -> None:
        """A state (or a lean one: the same fields, tuples for arrays), of any algorithm."""
        self.columns.add(
            msg.robot,
            msg.tick,
            msg.seq,
            msg.stamp,
            log_time,
            publish_time,
            msg.mode,
            self.PHASE[msg.phase],
            msg.position,
            msg.centroid,
            getattr(msg, "lam_max", math.nan),  # bound (17)'s figures: the paper's algorithms only
            getattr(msg, "lam_min", math.nan),
            getattr(msg, "beta_norm", math.nan),
        )

    def table(self) -> StateTable:
        a = self.columns.arrays()
        return StateTable(
            robot=a["robot"],
            tick=a["tick"],
            seq=a["seq"],
            stamp=a["stamp"],
            log_time=a["log_time"],
            publish_time=a["publish_time"],
            mode=a["mode"],
            phase=a["phase"],
            position=a["position"],
            centroid=a["centroid"],
            lam_max=a["lam_max"],
            lam_min=a["lam_min"],
            beta_norm=a["beta_norm"],
        )


@dataclass(frozen=True)
class CommandTable:
    """Every velocity command (C,), in log order."""

    robot: np.ndarray
    tick: np.ndarray  # the observation it answers
    seq: np.ndarray
    stamp: np.ndarray  # the robot's own clock, seconds since the start
    log_time: np.ndarray  # Unix ns
    velocity: np.ndarray  # (C, 2)


class CommandColumns:
    def __init__(self) -> None:
        self.columns = _Columns(
            [("robot", "i4"), ("tick", "i8"), ("seq", "i8"), ("stamp", "f8"), ("log_time", "i8"), ("velocity", "2f8")]
        )

    def add(self, msg: CommandMsg, log_time: int) -> None:
        """A command (or a lean one: the same fields, a pair for its velocity)."""
        self.columns.add(msg.robot, msg.tick, msg.seq, msg.stamp, log_time, msg.velocity)

    def table(self) -> CommandTable:
        a = self.columns.arrays()
        return CommandTable(**{name: a[name] for name in ("robot", "tick", "seq", "stamp", "log_time", "velocity")})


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
        self.columns = _Columns([("robot", "i4"), ("seq", "i8"), ("stamp", "f8"), ("log_time", "i8")])
        self.modes = array("b")  # every tuple, end to end
        self.lengths = array("q")

    def add(self, msg: FloodMsg, log_time: int) -> None:
        self.columns.add(msg.robot, msg.seq, msg.stamp, log_time)
        self.modes.extend(msg.modes)
        self.lengths.append(len(msg.modes))

    def table(self, n: int, true_time) -> FloodTable:
        a = self.columns.arrays()
        lengths = np.frombuffer(self.lengths, dtype=np.int64) if self.lengths else np.zeros(0, np.int64)
        flat = np.frombuffer(self.modes, dtype=np.int8) if self.modes else np.zeros(0, np.int8)
        rows = np.repeat(np.arange(lengths.size), lengths)
        cols = np.arange(flat.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        keep = cols < n
        modes = np.full((lengths.size, n), -1, dtype=np.int8)
        modes[rows[keep], cols[keep]] = flat[keep]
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
    """Fault decisions; their kind and reason as small codes until the end."""

    def __init__(self) -> None:
        self.columns = _Columns(
            [
                ("t", "f8"),
                ("kind", "i1"),
                ("sender", "i4"),
                ("receiver", "i4"),
                ("seq", "i8"),
                ("reason", "i1"),
                ("copies", "i4"),
            ]
        )
        self.kinds: dict[str, int] = {}
        self.reasons: dict[str, int] = {}

    def add(self, batch: FaultBatch) -> None:
        kinds, reasons = self.kinds, self.reasons
        for d in batch.decisions:
            kind = kinds.setdefault(d.kind, len(kinds))
            reason = reasons.setdefault(d.reason, len(reasons))
            self.columns.add(d.t, kind, d.sender, d.receiver, d.seq, reason, len(d.delays))

    def table(self) -> FaultTable:
        a = self.columns.arrays()
        return FaultTable(
            t=a["t"],
            kind=_named(self.kinds, a["kind"]),
            sender=a["sender"],
            receiver=a["receiver"],
            seq=a["seq"],
            reason=_named(self.reasons, a["reason"]),
            copies=a["copies"],
        )


def _named(codes: dict[str, int], values: np.ndarray) -> np.ndarray:
    """Codes back to their names, as a numpy str array."""
    names = np.array(sorted(codes, key=codes.get)) if codes else np.zeros(0, dtype=str)
    return names[values] if values.size else np.zeros(0, dtype=names.dtype)


@dataclass(frozen=True)
class Trajectories:
    """Where the world said each robot was, tick by tick (from its observations)."""

    tick: np.ndarray  # (T,) int
    t: np.ndarray  # (T,) world time of the tick (s)
    positions: np.ndarray  # (T, n, 2), NaN where a robot got no observation that tick


class ObservationColumns:
    """Positions per tick in columns, and each robot's neighbours as change points (they change rarely)."""

    def __init__(self) -> None:
        self.columns = _Columns([("tick", "i8"), ("robot", "i4"), ("x", "f8"), ("y", "f8"), ("stamp", "f8")])
        self.neighbour_ticks: dict[int, list[int]] = {}
        self.neighbour_sets: dict[int, list[tuple[int, ...]]] = {}
        self.last_seen: dict[int, int] = {}  # each robot's latest observed tick

    def add(self, obs: Observation) -> None:
        """An observation (or a lean one: the same fields, a tuple for its position)."""
        robot, tick, position = obs.robot, obs.tick, obs.position
        self.columns.add(tick, robot, position[0], position[1], obs.stamp)
        if tick > self.last_seen.get(robot, -1):
            self.last_seen[robot] = tick
        ticks = self.neighbour_ticks.setdefault(robot, [])
        sets = self.neighbour_sets.setdefault(robot, [])
        at = bisect.bisect_right(ticks, tick)  # observations come in tick order but for rare reorderings
        if at and sets[at - 1] == obs.neighbours:
            return  # no change since the change point before it
        ticks.insert(at, tick)
        sets.insert(at, tuple(obs.neighbours))

    def neighbours_at(self, robot: int, tick: int) -> tuple[int, ...] | None:
        """The neighbours robot was told at ``tick`` (None before its first observation)."""
        ticks = self.neighbour_ticks.get(robot)
        if not ticks:
            return None
        at = bisect.bisect_right(ticks, tick)
        return self.neighbour_sets[robot][at - 1] if at else None

    def last_tick(self, robot: int) -> int:
        return self.last_seen.get(robot, -1)

    def trajectories(self, n: int) -> Trajectories:
        """(T, n, 2) positions by tick; of two observations of one robot at one tick, the later in the log.
        The position columns are let go."""
        a = self.columns.arrays()
        self.columns = _Columns([])
        ticks, row = _distinct(a["tick"])
        order = np.arange(row.size)
        last = np.full(ticks.size, -1, dtype=np.int64)  # each tick's last observation: its time
        np.maximum.at(last, row, order)
        t = a["stamp"][last] if row.size else np.zeros(0)
        cell = row * n + a["robot"]
        cell[(a["robot"] < 0) | (a["robot"] >= n)] = -1
        latest = np.full(ticks.size * n, -1, dtype=np.int64)  # the last observation of each (tick, robot)
        np.maximum.at(latest, cell[cell >= 0], order[cell >= 0])
        have = np.flatnonzero(latest >= 0)
        positions = np.full((ticks.size * n, 2), np.nan)
        positions[have, 0] = a["x"][latest[have]]
        positions[have, 1] = a["y"][latest[have]]
        return Trajectories(tick=ticks.astype(int), t=t, positions=positions.reshape(ticks.size, n, 2))


def _distinct(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted distinct values, each value's index among them), without a sort when ``values`` is already
    in order (observations come tick by tick)."""
    if values.size and np.all(values[1:] >= values[:-1]):
        new = np.empty(values.size, dtype=bool)
        new[0], new[1:] = True, values[1:] != values[:-1]
        return values[new], np.cumsum(new) - 1
    return np.unique(values, return_inverse=True)
