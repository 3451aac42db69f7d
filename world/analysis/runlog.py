"""Reading a recorded run: a Python API for notebooks, and the base of ``rac inspect``, ``rac plot`` and
``rac check``.

One streaming pass over the file's records: every chunk is decompressed and its CRC checked on its own,
so a damaged chunk is reported and skipped, and a file cut short (a killed recorder) yields everything
up to its last complete chunk, with a note of what is missing. The pass reads the MCAP records itself
(https://mcap.dev/spec) rather than through the mcap library's stream reader, to check attachment CRCs
too, to recover channels from the summary section when the chunk declaring them is lost, to say at
which byte a file stops being readable, and to skip message indexes unread (on a 210k-message log,
0.9-1.7 s where the library's stream reader took 1.7-2.9 s). The tests check it against the library.

>>> run = read_run("logs/<run-id>.mcap")                    # doctest: +SKIP
>>> run.damage.describe()                                    # doctest: +SKIP
'intact (85 chunks, CRCs checked)'
>>> t, cost = run.truth.t, run.truth.cost                    # (T,) ground truth  # doctest: +SKIP
>>> p = run.trajectories().positions                         # (ticks, n, 2)  # doctest: +SKIP
>>> a = run.states(0).a_hat                                  # (S, m) robot 0's estimates  # doctest: +SKIP
>>> phi_hat = run.phi_hat(0)                                 # (Ny, Nx) its final estimate  # doctest: +SKIP
>>> run.phase_intervals(0)                                   # [(start, end, phase), ...]  # doctest: +SKIP
>>> m = run.messages                                         # every header as (N,) arrays  # doctest: +SKIP
>>> lt = m.log_time[m.of("/robot/0/state")]                  # Unix ns  # doctest: +SKIP
>>> f = run.fault_table()                                    # fault decisions as (F,) arrays  # doctest: +SKIP

Times: ``log_time`` is the recorder's receive time (Unix ns); ``run_time(log_time)`` converts it to run
seconds; events and observations carry their tick, and tick * dt is the true (world) time.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import struct
import tomllib
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from agents.basis import GaussianBasis
from protocol.config import Scenario, scenario_from_dict
from protocol.errors import ConfigError, LogReadError
from protocol.messages import PHASES
from protocol.recording import REJECTED_TOPIC, SequenceTracker

MAGIC = b"\x89MCAP0\r\n"
MODE_NAMES = ("partition", "explore", "cover")  # protocol.flooding.Mode, by value


@dataclass(frozen=True)
class Record:
    """One message: its topic, times (Unix ns), sender sequence number and JSON payload (bytes)."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class Damage:
    """What could not be read, and why."""

    truncated: bool = False  # the file ends before its footer (the recorder did not finish it)
    corrupt_chunks: list[str] = field(default_factory=list)  # one line per chunk skipped (CRC, compression)
    error: str = ""  # the read error that ended the pass, if any
    chunks_read: int = 0
    corrupt_attachments: list[str] = field(default_factory=list)  # attachments whose CRC failed (skipped)
    unknown_channel_messages: int = 0  # messages whose channel was declared in a chunk that was lost
    bytes_read: int = 0  # how far into the file the pass got

    @property
    def ok(self) -> bool:
        return not (self.truncated or self.corrupt_chunks or self.error or self.corrupt_attachments
                    or self.unknown_channel_messages)

    def describe(self) -> str:
        if self.ok:
            return f"intact ({self.chunks_read} chunks, CRCs checked)"
        parts = []
        if self.truncated:
            parts.append(f"truncated: no footer, {self.chunks_read} complete chunks read"
                         + (f" ({self.error})" if self.error else ""))
        elif self.error:
            parts.append(f"unreadable after byte {self.bytes_read}, {self.chunks_read} chunks read ({self.error})")
        parts += [f"corrupt chunk skipped: {c}" for c in self.corrupt_chunks]
        parts += [f"corrupt attachment skipped: {a}" for a in self.corrupt_attachments]
        if self.unknown_channel_messages:
            parts.append(f"{self.unknown_channel_messages} messages on channels declared in lost chunks skipped")
        return "; ".join(parts)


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


@dataclass
class StateSeries:
    """One robot's published states: (S,) or (S, m)."""

    stamp: np.ndarray  # its own clock, seconds since the run's start
    log_time: np.ndarray  # Unix ns, when the recorder got it
    tick: np.ndarray
    position: np.ndarray  # (S, 2)
    a_hat: np.ndarray  # (S, m)
    centroid: np.ndarray  # (S, 2)
    mode: np.ndarray
    phase: np.ndarray  # index into protocol.messages.PHASES
    used: list[tuple[int, ...]]
    lam_max: np.ndarray
    lam_min: np.ndarray
    beta_norm: np.ndarray


@dataclass(frozen=True)
class MessageTable:
    """Every message's header as arrays (N,), in file order (the recorder's receive order)."""

    topics: tuple[str, ...]  # the distinct topics, sorted; ``topic_index`` points into it
    topic_index: np.ndarray  # (N,) int
    log_time: np.ndarray  # (N,) int64, Unix ns (the recorder's clock)
    publish_time: np.ndarray  # (N,) int64, Unix ns (the sender's clock)
    sequence: np.ndarray  # (N,) int64, the sender's sequence number on that topic
    size: np.ndarray  # (N,) int64, payload bytes

    def of(self, topic: str) -> np.ndarray:
        """(N,) bool: the messages of one topic."""
        try:
            return self.topic_index == self.topics.index(topic)
        except ValueError:
            return np.zeros(self.topic_index.shape, dtype=bool)


@dataclass(frozen=True)
class ChannelStats:
    """One topic's traffic: count, payload bytes, first and last log_time (Unix ns)."""

    topic: str
    schema: str
    count: int
    bytes: int
    first_ns: int
    last_ns: int


@dataclass(frozen=True)
class Trajectories:
    """Where the world said each robot was, tick by tick (from its observations)."""

    tick: np.ndarray  # (T,) int
    t: np.ndarray  # (T,) world time of the tick (s)
    positions: np.ndarray  # (T, n, 2), NaN where a robot got no observation that tick


@dataclass(frozen=True)
class ModeChange:
    """A robot entering a mode or a phase."""

    robot: int
    t: float  # true time (s): tick * dt of the observation it acted on, else ``received``
    stamp: float  # the robot's own clock (s since the start)
    received: float  # run time of the recorder's receive time (s; delivery latency included)
    kind: str  # "mode" or "phase"
    value: str  # the mode (partition, explore, cover) or phase (stopped, wait, tour, cover)


@dataclass(frozen=True)
class FaultTable:
    """Network fault decisions (F,), as the receivers logged them on ``/faults/<receiver>``, in log order."""

    t: np.ndarray  # (F,) true time of the decision (s)
    kind: np.ndarray  # (F,) str: the message kind (flood, state)
    sender: np.ndarray  # (F,) int, -1 unknown
    receiver: np.ndarray  # (F,) int, -1 unknown
    seq: np.ndarray  # (F,) int: the sender's sequence number, -1 unknown
    reason: np.ndarray  # (F,) str: deliver, delay, duplicate, loss, burst-loss, partition, collision
    copies: np.ndarray  # (F,) int: copies delivered (0: lost)

    @property
    def lost(self) -> np.ndarray:
        """(F,) bool: the message never reached the receiver."""
        return self.copies == 0

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class ProcessFault:
    """A robot process paused, resumed, crashed or restarted by the launcher (``/faults/processes``)."""

    kind: str  # pause, resume, crash, restart
    robot: int
    t: float  # true time (s)


LOST_REASONS = ("loss", "burst-loss", "partition", "collision")


def sender_of(topic: str) -> str:
    """Who publishes a topic: ``robot 3`` (/robot/3/..., /faults/3), ``launcher`` or ``world``."""
    parts = topic.strip("/").split("/")
    if parts[0] == "robot" and len(parts) >= 2:
        return f"robot {parts[1]}"
    if parts[0] == "faults" and len(parts) == 2:
        return "launcher" if parts[1] == "processes" else f"robot {parts[1]}"
    if parts[0] == "_recorder":
        return "recorder"
    return "world"


def _nan(x: Any) -> float:
    return np.nan if x is None else float(x)


def _int_or(x: Any, default: int = -1) -> int:
    return x if isinstance(x, int) and not isinstance(x, bool) else default


def _decode_a_hat(value: Any, m: int) -> np.ndarray | None:
    """a_hat as sent: base64 of little-endian float64 (older logs: a JSON list)."""
    try:
        if isinstance(value, str):
            a = np.frombuffer(base64.b64decode(value), dtype="<f8").astype(float)
        elif isinstance(value, list):
            a = np.array(value, dtype=float)
        else:
            return None
    except (binascii.Error, ValueError, TypeError):
        return None
    return a if a.size == m else None


class RunLog:
    """A recorded run. Arrays are built on first use from the records."""

    def __init__(self, path: Path, records: list[Record], schemas: dict[str, str], metadata: dict[str, dict],
                 attachments: dict[str, bytes], damage: Damage, file_bytes: int) -> None:
        self.path = path
        self.records = records
        self.schemas = schemas  # topic -> schema name
        self.metadata = metadata
        self.attachments = attachments
        self.damage = damage
        self.file_bytes = file_bytes
        self._by_topic: dict[str, list[Record]] = defaultdict(list)
        for r in records:
            self._by_topic[r.topic].append(r)

    # -- what the run was

    @property
    def run_id(self) -> str:
        return self.metadata.get("run", {}).get("run_id", self.path.stem)

    @cached_property
    def scenario(self) -> Scenario | None:
        toml = self.metadata.get("scenario", {}).get("toml")
        if toml is None:
            return None
        try:
            return scenario_from_dict(tomllib.loads(toml))
        except (tomllib.TOMLDecodeError, ConfigError):
            return None

    @property
    def n(self) -> int:
        if self.scenario is not None:
            return self.scenario.robots.count
        ids = {int(t.split("/")[2]) for t in self._by_topic if t.startswith("/robot/")}
        return max(ids) + 1 if ids else 0

    @cached_property
    def start_unix_ns(self) -> int | None:
        for r in self.topic("/control/start"):
            try:
                return int(r.json()["start_unix_ns"])
            except (ValueError, KeyError, TypeError):
                continue
        return None

    @cached_property
    def speedup(self) -> float:
        """Simulated seconds per wall second: from the start message, else the scenario, else 1."""
        for r in self.topic("/control/start"):
            try:
                return float(r.json()["speedup"])
            except (ValueError, KeyError, TypeError):
                continue
        return self.scenario.network.speedup if self.scenario is not None else 1.0

    def run_time(self, unix_ns: np.ndarray | int) -> np.ndarray:
        """Run (simulated) seconds of recorder times: (log_time - start) * speedup / 1e9.

        Before the start message is known, the first message's log_time stands in for the start."""
        start = self.start_unix_ns
        if start is None:
            start = self.records[0].log_time if self.records else 0
        return (np.asarray(unix_ns, dtype=np.int64) - start) * (self.speedup / 1e9)

    @cached_property
    def recorder_summary(self) -> dict | None:
        """The recorder's closing counts and sequence gaps (None if it never finished, or is unreadable:
        metadata records carry no CRC)."""
        raw = self.metadata.get("recorder", {}).get("summary")
        try:
            summary = json.loads(raw) if raw else None
        except ValueError:
            return None
        return summary if isinstance(summary, dict) else None

    @cached_property
    def basis(self) -> dict | None:
        raw = self.attachments.get("basis.json")
        return json.loads(raw) if raw else None

    @cached_property
    def basis_functions(self) -> GaussianBasis | None:
        """The Gaussian basis of eq 4 from ``basis.json`` (None when the attachment is missing)."""
        b = self.basis
        if b is None:
            return None
        return GaussianBasis(cx=np.array(b["cx"], dtype=float), cy=np.array(b["cy"], dtype=float),
                             sigma=float(b["sigma"]))

    @cached_property
    def kmeans_cost(self) -> float | None:
        """The near-optimal (weighted k-means) cost H*: from ``basis.json``, else from the world's final
        summary (its cost over its cost ratio); None when neither holds it."""
        value = (self.basis or {}).get("kmeans_cost")
        if isinstance(value, (int, float)) and np.isfinite(value) and value > 0:
            return float(value)
        summary = (self.final_status() or {}).get("summary") or {}
        cost, ratio = summary.get("cost"), summary.get("cost_ratio")
        if isinstance(cost, (int, float)) and isinstance(ratio, (int, float)) and ratio > 0 and cost > 0:
            return float(cost) / float(ratio)
        return None

    @property
    def m(self) -> int:
        return 0 if self.basis is None else len(self.basis["cx"]) * len(self.basis["cy"])

    def grid(self, name: str) -> np.ndarray | None:
        """An attached grid: ``phi`` (true) or ``phi_optimal`` (K^T a of the LP), (Ny, Nx)."""
        raw = self.attachments.get(f"{name}.npy")
        return None if raw is None else np.load(io.BytesIO(raw), allow_pickle=False)

    def evaluate_basis(self, a: np.ndarray) -> np.ndarray | None:
        """K^T a on the attached integration grid: a (m,) -> (Ny, Nx), rows = y (None without a basis)."""
        basis, b = self.basis_functions, self.basis
        if basis is None or b is None:
            return None
        xs, ys = np.array(b["grid_x"], dtype=float), np.array(b["grid_y"], dtype=float)
        return basis.on_grid(np.asarray(a, dtype=float), basis.factor_x(xs), basis.factor_y(ys))

    def phi_hat(self, robot: int) -> np.ndarray | None:
        """Robot ``robot``'s last estimate phi_hat = K^T a_hat on the integration grid, (Ny, Nx)."""
        a = self.final_a_hat()
        if robot >= len(a) or not np.all(np.isfinite(a[robot])):
            return None
        return self.evaluate_basis(a[robot])

    def missing(self) -> list[str]:
        """What a complete log has and this one lacks, one phrase each (empty for a complete log)."""
        out = []
        if self.damage.truncated:
            last = self.run_time(self.records[-1].log_time) if self.records else float("nan")
            out.append(f"everything recorded after the last complete chunk (messages end at run time {last:.2f} s)")
        for name, what in (("run", "the run metadata"), ("scenario", "the scenario"),
                           ("stop", "the stop record"), ("recorder", "the recorder's summary (gaps are "
                                                                     "recomputed from the records)")):
            if name not in self.metadata:
                out.append(what)
        for name in ("phi.npy", "phi_optimal.npy", "basis.json"):
            if name not in self.attachments:
                out.append(f"attachment {name}")
        if self.final_status() is None:
            out.append("the world's final status")
        if not self.topic("/world/truth"):
            out.append("ground-truth samples")
        return out

    # -- messages

    @property
    def topics(self) -> list[str]:
        return sorted(self._by_topic)

    def topic(self, topic: str) -> list[Record]:
        return self._by_topic.get(topic, [])

    def json(self, topic: str) -> list[Any]:
        out = []
        for r in self.topic(topic):
            try:
                out.append(r.json())
            except ValueError:
                continue
        return out

    def last_json(self, topic: str) -> Any | None:
        """The last decodable message of a topic (decodes only from the end)."""
        for r in reversed(self.topic(topic)):
            try:
                return r.json()
            except ValueError:
                continue
        return None

    @cached_property
    def messages(self) -> MessageTable:
        """Every message's header as arrays, without decoding a payload."""
        topics = tuple(self.topics)
        index = {t: k for k, t in enumerate(topics)}
        n = len(self.records)
        return MessageTable(
            topics=topics,
            topic_index=np.fromiter((index[r.topic] for r in self.records), dtype=np.int32, count=n),
            log_time=np.fromiter((r.log_time for r in self.records), dtype=np.int64, count=n),
            publish_time=np.fromiter((r.publish_time for r in self.records), dtype=np.int64, count=n),
            sequence=np.fromiter((r.sequence for r in self.records), dtype=np.int64, count=n),
            size=np.fromiter((len(r.data) for r in self.records), dtype=np.int64, count=n))

    def channel_stats(self) -> dict[str, ChannelStats]:
        """Per topic: count, payload bytes and log-time span, from the records (no payload decoded)."""
        out = {}
        for topic in self.topics:
            rs = self._by_topic[topic]
            out[topic] = ChannelStats(topic=topic, schema=self.schemas.get(topic, ""), count=len(rs),
                                      bytes=sum(len(r.data) for r in rs), first_ns=min(r.log_time for r in rs),
                                      last_ns=max(r.log_time for r in rs))
        return out

    def recount_sequences(self) -> dict[str, Any]:
        """Sequence gaps, duplicates and reorderings per topic, recomputed from the records in file order
        (the recorder's receive order), in the form of the recorder summary's: gaps, total_gaps,
        before_join, duplicates, reordered. A lost chunk shows up as gaps."""
        tracker = SequenceTracker()
        for r in self.records:
            if r.topic != REJECTED_TOPIC:
                tracker.see(r.topic, r.sequence)
        return tracker.summary()

    @cached_property
    def truth(self) -> TruthSeries:
        rows = self.json("/world/truth")
        n = self.n
        T = len(rows)

        def per_robot(key: str) -> np.ndarray:
            out = np.full((T, n), np.nan)
            for k, row in enumerate(rows):
                vals = row.get(key) or []
                out[k, :len(vals)] = [_nan(v) for v in vals[:n]]
            return out

        errors = {}
        for key in ("linf", "l2", "linf_opt", "l2_opt"):
            e = np.full((T, n), np.nan)
            for k, row in enumerate(rows):
                vals = row.get("errors", {}).get(key) or []
                e[k, :len(vals)] = [_nan(v) for v in vals[:n]]
            errors[key] = e
        positions = np.full((T, n, 2), np.nan)
        for k, row in enumerate(rows):
            pos = np.array(row.get("positions") or [], dtype=float).reshape(-1, 2)
            positions[k, :len(pos)] = pos[:n]
        scalar = lambda key: np.array([_nan(r.get(key)) for r in rows])  # noqa: E731
        modes = per_robot("modes")
        alive = np.ones((T, n), dtype=bool)  # a robot the sample does not mention counts as alive
        for k, row in enumerate(rows):
            flags = [bool(a) for a in (row.get("alive") or [])[:n]]
            alive[k, :len(flags)] = flags
        return TruthSeries(t=scalar("t"), cost=scalar("cost"), cost_model=scalar("cost_model"),
                           lyapunov=scalar("lyapunov"), positions=positions, centroid_error=per_robot("centroid_error"),
                           consensus=scalar("consensus"), param_error=per_robot("param_error"), bound=scalar("bound"),
                           min_eig_sum=scalar("min_eig_sum"), errors=errors,
                           modes=np.nan_to_num(modes, nan=-1).astype(int), alive=alive,
                           missed_ticks=scalar("missed_ticks"))

    def states(self, robot: int) -> StateSeries:
        rows, times = [], []
        for r in self.topic(f"/robot/{robot}/state"):
            try:
                rows.append(r.json())
                times.append(r.log_time)
            except ValueError:
                continue
        m = self.m
        a = np.full((len(rows), m), np.nan)
        for k, row in enumerate(rows):
            decoded = _decode_a_hat(row.get("a_hat"), m)
            if decoded is not None:
                a[k] = decoded
        col = lambda key: np.array([_nan(r.get(key)) for r in rows])  # noqa: E731
        return StateSeries(stamp=col("stamp"), log_time=np.array(times, dtype=np.int64), tick=col("tick"),
                           position=np.array([r.get("position", [np.nan] * 2) for r in rows], dtype=float).reshape(-1, 2),
                           a_hat=a, centroid=np.array([r.get("centroid", [np.nan] * 2) for r in rows],
                                                     dtype=float).reshape(-1, 2),
                           mode=col("mode"), phase=np.array([PHASES.index(r["phase"]) if r.get("phase") in PHASES
                                                             else -1 for r in rows]),
                           used=[tuple(r.get("used", ())) for r in rows], lam_max=col("lam_max"),
                           lam_min=col("lam_min"), beta_norm=col("beta_norm"))

    def final_states(self) -> list[dict | None]:
        """Each robot's last state message (n,), decoding only those."""
        return [self.last_json(f"/robot/{i}/state") for i in range(self.n)]

    def final_a_hat(self) -> np.ndarray:
        """(n, m) each robot's last parameter estimate a_hat (NaN rows for robots without a state)."""
        out = np.full((self.n, self.m), np.nan)
        for i, state in enumerate(self.final_states()):
            decoded = None if state is None else _decode_a_hat(state.get("a_hat"), self.m)
            if decoded is not None:
                out[i] = decoded
        return out

    def events(self, robot: int | None = None) -> list[dict]:
        """Robot events (mode changes, tours, rejected messages), each with ``robot`` and its ``stamp``."""
        robots = range(self.n) if robot is None else [robot]
        out = [e for i in robots for e in self.json(f"/robot/{i}/event")]
        return sorted(out, key=lambda e: (e.get("stamp", 0.0), e.get("robot", 0)))

    @property
    def dt(self) -> float | None:
        return self.scenario.run.dt if self.scenario is not None else None

    def _true_time(self, msg: dict, tick: Any, log_time: int) -> float:
        """tick * dt when the message names its tick, else the run time of its receive time."""
        dt = self.dt
        if dt is not None and isinstance(tick, int) and not isinstance(tick, bool):
            return tick * dt
        return float(self.run_time(log_time))

    def event_records(self, robot: int) -> list[tuple[float, float, dict]]:
        """(true time (s), run time of the recorder's receive time (s), event) of a robot's events, in
        order. The true time is tick * dt of the observation the robot acted on."""
        out = []
        for r in self.topic(f"/robot/{robot}/event"):
            try:
                e = r.json()
            except ValueError:
                continue
            if isinstance(e, dict):
                out.append((self._true_time(e, (e.get("data") or {}).get("tick"), r.log_time),
                            float(self.run_time(r.log_time)), e))
        return out

    def mode_changes(self, robot: int | None = None) -> list[ModeChange]:
        """Mode and phase changes from the robots' events, by robot then time. The start phase is not an
        event: see ``initial_phase``."""
        robots = range(self.n) if robot is None else [robot]
        out = []
        for i in robots:
            for t, received, e in self.event_records(i):
                data = e.get("data") or {}
                for kind in ("mode", "phase"):
                    if e.get("event") == kind and isinstance(data.get(kind), str):
                        out.append(ModeChange(i, t, _nan(e.get("stamp")), received, kind, data[kind]))
        return out

    def _edge_state(self, robot: int, *, last: bool) -> tuple[dict, int] | None:
        rs = self.topic(f"/robot/{robot}/state")
        for r in (reversed(rs) if last else rs):
            try:
                obj = r.json()
            except ValueError:
                continue
            if isinstance(obj, dict):
                return obj, r.log_time
        return None

    def initial_phase(self, robot: int) -> str | None:
        """The phase of a robot's first state message."""
        first = self._edge_state(robot, last=False)
        phase = None if first is None else first[0].get("phase")
        return phase if isinstance(phase, str) else None

    def phase_intervals(self, robot: int) -> list[tuple[float, float, str]]:
        """(start, end, phase) in true time (s), from the robot's first state message to its last. Phases
        change at its events: mode explore -> stopped, a tour planned -> wait, phase tour -> tour, mode
        cover -> cover (and mode partition -> partition, after a restart)."""
        first, last = self._edge_state(robot, last=False), self._edge_state(robot, last=True)
        if first is None or last is None or not isinstance(first[0].get("phase"), str):
            return []
        phase = first[0]["phase"]
        start = self._true_time(first[0], first[0].get("tick"), first[1])
        end = self._true_time(last[0], last[0].get("tick"), last[1])
        out = []
        for t, _received, e in self.event_records(robot):
            data = e.get("data") or {}
            kind = e.get("event")
            new = {"mode": {"explore": "stopped", "cover": "cover", "partition": "partition"}.get(data.get("mode")),
                   "tour": "wait", "phase": data.get("phase")}.get(kind)
            if not isinstance(new, str) or new == phase:
                continue
            t = min(max(t, start), end)
            out.append((start, t, phase))  # possibly empty: a robot can leave a phase on the step it entered
            start, phase = t, new
        out.append((start, max(end, start), phase))
        return out

    def floods(self, robot: int) -> list[tuple[int, int, dict]]:
        """(log_time, publish_time, message) of each of a robot's Algorithm 2 broadcasts."""
        out = []
        for r in self.topic(f"/robot/{robot}/flood"):
            try:
                out.append((r.log_time, r.publish_time, r.json()))
            except ValueError:
                continue
        return out

    def observations(self, robot: int) -> list[dict]:
        return self.json(f"/world/obs/{robot}")

    def trajectories(self) -> Trajectories:
        """Every robot's position at every tick, from the world's observations."""
        n = self.n
        rows: list[tuple[int, int, float, list]] = []
        for i in range(n):
            for obs in self.observations(i):
                tick, pos = obs.get("tick"), obs.get("position")
                if isinstance(tick, int) and isinstance(pos, list) and len(pos) == 2:
                    rows.append((i, tick, _nan(obs.get("stamp")), pos))
        ticks = np.array(sorted({r[1] for r in rows}), dtype=int)
        where = {int(k): j for j, k in enumerate(ticks)}
        t = np.full(ticks.size, np.nan)
        positions = np.full((ticks.size, n, 2), np.nan)
        for i, tick, stamp, pos in rows:
            j = where[tick]
            t[j] = stamp
            positions[j, i] = pos
        return Trajectories(tick=ticks, t=t, positions=positions)

    def faults(self) -> list[dict]:
        """Fault-injection decisions, as every receiver logged them."""
        return [f for topic in self.topics if topic.startswith("/faults/") for f in self.json(topic)]

    def fault_table(self) -> FaultTable:
        """The network fault decisions as arrays (empty when the run injected none). Reads the receivers'
        batches ``{"receiver": r, "decisions": [[t, kind, sender, seq, reason, delays], ...]}``, and single
        decisions ``{"time", "kind", "sender", "receiver", "seq", "decision"}``."""
        rows: list[tuple[float, str, int, int, int, str, int]] = []
        for topic in self.topics:
            if not topic.startswith("/faults/") or topic == "/faults/processes":
                continue
            for obj in self.json(topic):
                if not isinstance(obj, dict):
                    continue
                if isinstance(obj.get("decisions"), list):
                    receiver = _int_or(obj.get("receiver"))
                    for d in obj["decisions"]:
                        if isinstance(d, list) and len(d) >= 6 and isinstance(d[5], list):
                            rows.append((_nan(d[0]), str(d[1]), _int_or(d[2]), receiver, _int_or(d[3]), str(d[4]),
                                         len(d[5])))
                elif "decision" in obj:
                    reason = str(obj["decision"])
                    rows.append((_nan(obj.get("time")), str(obj.get("kind", "")), _int_or(obj.get("sender")),
                                 _int_or(obj.get("receiver")), _int_or(obj.get("seq")), reason,
                                 0 if reason in LOST_REASONS else 1))
        column = lambda k, dtype: np.array([r[k] for r in rows], dtype=dtype)  # noqa: E731
        return FaultTable(t=column(0, float), kind=column(1, str), sender=column(2, int), receiver=column(3, int),
                          seq=column(4, int), reason=column(5, str), copies=column(6, int))

    def process_faults(self) -> list[ProcessFault]:
        """The launcher's pauses, resumes, crashes and restarts of robot processes, in order."""
        out = []
        for obj in self.json("/faults/processes"):
            if isinstance(obj, dict) and isinstance(obj.get("kind"), str) and isinstance(obj.get("robot"), int):
                out.append(ProcessFault(obj["kind"], obj["robot"], _nan(obj.get("t"))))
        return out

    def world_log(self) -> list[dict]:
        return self.json("/world/log")

    def status(self) -> list[dict]:
        return self.json("/world/status")

    def final_status(self) -> dict | None:
        done = [s for s in self.status() if s.get("status") in ("done", "failed")]
        return done[-1] if done else None


# ----------------------------------------------------------------------------- the pass over the file
# The MCAP records used (https://mcap.dev/spec): each is opcode u8, length u64, content.

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_ATTACHMENT, _METADATA, _DATA_END = 0x09, 0x0C, 0x0F
_RECORD_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
                 0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
                 0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
                 0x0E: "summary offset", 0x0F: "data end"}
_OP_LEN = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start and end time, uncompressed size and CRC
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


class _Malformed(ValueError):
    """A record's content does not parse."""


def _string(buf: memoryview | bytes, pos: int) -> tuple[str, int]:
    (length,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + length
    if end > len(buf):
        raise _Malformed("a string runs past its record")
    return bytes(buf[pos + 4:end]).decode("utf-8", errors="replace"), end


def _string_map(buf: memoryview | bytes, pos: int) -> tuple[dict[str, str], int]:
    (length,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + length
    if end > len(buf):
        raise _Malformed("a map runs past its record")
    out, p = {}, pos + 4
    while p < end:
        key, p = _string(buf, p)
        value, p = _string(buf, p)
        out[key] = value
    return out, end


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        try:
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise _Malformed(f"zstd: {exc}") from None
    if compression == "lz4":
        import lz4.frame

        try:
            return lz4.frame.decompress(bytes(data))
        except RuntimeError as exc:
            raise _Malformed(f"lz4: {exc}") from None
    raise _Malformed(f"unsupported compression {compression!r}")


class _Pass:
    """What one pass over a file collects."""

    def __init__(self, check_crcs: bool) -> None:
        self.check_crcs = check_crcs
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, int]] = {}  # id -> (topic, schema id)
        self.messages: list[tuple[int, int, int, int, bytes]] = []  # channel, log, publish, sequence, data
        self.metadata: dict[str, dict] = {}
        self.attachments: dict[str, bytes] = {}
        self.damage = Damage()
        self.footer = False

    def schema(self, content: memoryview | bytes) -> None:
        (sid,) = _U16.unpack_from(content, 0)
        name, _ = _string(content, 2)
        self.schemas.setdefault(sid, name)

    def channel(self, content: memoryview | bytes) -> None:
        cid, sid = struct.unpack_from("<HH", content, 0)
        topic, _ = _string(content, 4)
        self.channels.setdefault(cid, (topic, sid))

    def chunk(self, content: memoryview, index: int) -> None:
        start_ns, end_ns, size, crc = _CHUNK_HEAD.unpack_from(content, 0)
        try:
            compression, p = _string(content, _CHUNK_HEAD.size)
            (length,) = _U64.unpack_from(content, p)
            if p + 8 + length > len(content):
                raise _Malformed("its records run past the chunk")
            data = _decompress(compression, content[p + 8:p + 8 + length], size)
            if len(data) != size:
                raise _Malformed(f"decompressed to {len(data)} bytes, expected {size}")
            if self.check_crcs and crc != 0 and zlib.crc32(data) != crc:
                raise _Malformed(f"CRC mismatch: expected {crc:#010x}, got {zlib.crc32(data):#010x}")
            found = self._chunk_records(data)
        except (_Malformed, struct.error, zlib.error, RuntimeError, ValueError) as exc:
            self.damage.corrupt_chunks.append(f"chunk {index} with messages from {start_ns} to {end_ns} (ns): {exc}")
            return
        self.damage.chunks_read += 1
        self.messages.extend(found)

    def _chunk_records(self, data: bytes) -> list[tuple[int, int, int, int, bytes]]:
        found = []
        pos, end = 0, len(data)
        unpack_op, unpack_head = _OP_LEN.unpack_from, _MESSAGE_HEAD.unpack_from
        while pos < end:
            if pos + 9 > end:
                raise _Malformed("it ends inside a record header")
            op, length = unpack_op(data, pos)
            start, stop = pos + 9, pos + 9 + length
            if stop > end:
                raise _Malformed(f"a {_RECORD_NAMES.get(op, f'opcode {op:#x}')} record runs past the chunk")
            if op == _MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise _Malformed("a message record is shorter than its header")
                channel, sequence, log_time, publish_time = unpack_head(data, start)
                found.append((channel, log_time, publish_time, sequence, data[start + _MESSAGE_HEAD.size:stop]))
            elif op == _SCHEMA:
                self.schema(data[start:stop])
            elif op == _CHANNEL:
                self.channel(data[start:stop])
            pos = stop
        return found

    def attachment(self, content: memoryview) -> None:
        name, p = _string(content, 16)
        _media, p = _string(content, p)
        (length,) = _U64.unpack_from(content, p)
        data = bytes(content[p + 8:p + 8 + length])
        (crc,) = _U32.unpack_from(content, p + 8 + length)
        if self.check_crcs and crc != 0 and zlib.crc32(content[:p + 8 + length]) != crc:
            self.damage.corrupt_attachments.append(f"{name}: CRC mismatch")
            return
        self.attachments[name] = data

    def metadata_record(self, content: memoryview) -> None:
        name, p = _string(content, 0)
        values, _ = _string_map(content, p)
        self.metadata[name] = values


def _scan(buf: memoryview, state: _Pass) -> None:
    """Walk the top-level records after the magic; stop at the footer or at the first unreadable record."""
    pos, size, chunks = len(MAGIC), len(buf), 0
    while True:
        state.damage.bytes_read = pos
        if pos >= size:
            state.damage.error = f"the file ends at byte {size} without a footer"
            return
        if pos + 9 > size:
            state.damage.error = f"the file ends inside a record header at byte {pos}"
            return
        op, length = _OP_LEN.unpack_from(buf, pos)
        name = _RECORD_NAMES.get(op, f"unknown (opcode {op:#x})")
        stop = pos + 9 + length
        if stop > size:
            state.damage.error = (f"the file ends inside a {name} record at byte {pos}: "
                                  f"{size - pos - 9} of its {length} bytes present")
            return
        content = buf[pos + 9:stop]
        try:
            if op == _CHUNK:
                state.chunk(content, chunks)
                chunks += 1
            elif op == _MESSAGE:
                channel, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(content, 0)
                state.messages.append((channel, log_time, publish_time, sequence,
                                       bytes(content[_MESSAGE_HEAD.size:])))
            elif op == _SCHEMA:
                state.schema(content)
            elif op == _CHANNEL:
                state.channel(content)
            elif op == _METADATA:
                state.metadata_record(content)
            elif op == _ATTACHMENT:
                state.attachment(content)
            elif op == _FOOTER:
                state.footer = True
                state.damage.bytes_read = stop
                return
        except (_Malformed, struct.error) as exc:
            state.damage.error = f"unreadable {name} record at byte {pos}: {exc}"
            return
        pos = stop


def read_run(path: str | Path, *, check_crcs: bool = True) -> RunLog:
    """Read a run's MCAP file, whatever state it is in; ``damage`` says what could not be read."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            raw = handle.read()
    except OSError as exc:
        raise LogReadError(f"{path}: expected a readable MCAP file, got {exc.strerror or exc}") from None
    if not raw:
        raise LogReadError(f"{path}: expected an MCAP log of a run, got an empty file")
    if not raw.startswith(MAGIC):
        if MAGIC.startswith(raw):
            raise LogReadError(f"{path}: expected an MCAP log of a run, got only {len(raw)} bytes of its magic")
        raise LogReadError(f"{path}: expected an MCAP log of a run, got a file that does not start with MCAP's "
                           f"magic bytes (it starts with {raw[:8]!r})")
    state = _Pass(check_crcs)
    _scan(memoryview(raw), state)
    damage = state.damage
    # a pass stopped early by a damaged record, in a file that does end like an MCAP file, is not a
    # truncation: the footer is there, the pass could not reach it
    damage.truncated = not state.footer and not (len(raw) >= 2 * len(MAGIC) and raw.endswith(MAGIC))
    if state.footer:
        damage.error = ""
    topic_schema = {topic: state.schemas.get(sid, "") for topic, sid in state.channels.values()}
    records = []
    for channel, log_time, publish_time, sequence, data in state.messages:
        known = state.channels.get(channel)
        if known is None:
            damage.unknown_channel_messages += 1
            continue
        records.append(Record(known[0], log_time, publish_time, sequence, data))
    if not state.schemas and not records and not state.metadata:
        raise LogReadError(f"{path}: expected an MCAP log of a run, got {len(raw)} bytes with no complete record: "
                           f"{damage.error or 'no records'}")
    return RunLog(path, records, topic_schema, state.metadata, state.attachments, damage, len(raw))
