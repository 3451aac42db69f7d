"""Reading a recorded run: a Python API for notebooks, and the base of ``rac inspect``, ``rac plot`` and
``rac check``.

One streaming pass over the file's records: every chunk is decompressed and its CRC checked on its own,
so a damaged chunk is reported and skipped, and a file cut short (a killed recorder) yields everything
up to its last complete chunk, with a note of what is missing.

>>> run = read_run("logs/<run-id>.mcap")                    # doctest: +SKIP
>>> t, cost = run.truth.t, run.truth.cost                    # doctest: +SKIP
>>> a = run.states(0).a_hat                                  # (samples, m)  # doctest: +SKIP
"""

from __future__ import annotations

import base64
import io
import json
import tomllib
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from protocol.config import Scenario, scenario_from_dict
from protocol.errors import ConfigError, LogReadError
from protocol.messages import PHASES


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

    @property
    def ok(self) -> bool:
        return not (self.truncated or self.corrupt_chunks or self.error)

    def describe(self) -> str:
        if self.ok:
            return f"intact ({self.chunks_read} chunks, CRCs checked)"
        parts = []
        if self.truncated:
            parts.append(f"truncated: no footer, {self.chunks_read} complete chunks read"
                         + (f" ({self.error})" if self.error else ""))
        parts += [f"corrupt chunk skipped: {c}" for c in self.corrupt_chunks]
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


def _nan(x: Any) -> float:
    return np.nan if x is None else float(x)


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
    def recorder_summary(self) -> dict | None:
        raw = self.metadata.get("recorder", {}).get("summary")
        return json.loads(raw) if raw else None

    @cached_property
    def basis(self) -> dict | None:
        raw = self.attachments.get("basis.json")
        return json.loads(raw) if raw else None

    def grid(self, name: str) -> np.ndarray | None:
        """An attached grid: ``phi`` (true) or ``phi_optimal`` (K^T a of the LP), (Ny, Nx)."""
        raw = self.attachments.get(f"{name}.npy")
        return None if raw is None else np.load(io.BytesIO(raw), allow_pickle=False)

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
        alive = np.array([[bool(a) for a in (r.get("alive") or [True] * n)[:n]] for r in rows]).reshape(T, n)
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
        m = len(self.basis["cx"]) * len(self.basis["cy"]) if self.basis else 0
        a = np.full((len(rows), m), np.nan)
        for k, row in enumerate(rows):
            try:
                a[k] = np.frombuffer(base64.b64decode(row["a_hat"]), dtype="<f8")
            except (KeyError, ValueError, TypeError):
                pass
        col = lambda key: np.array([_nan(r.get(key)) for r in rows])  # noqa: E731
        return StateSeries(stamp=col("stamp"), log_time=np.array(times, dtype=np.int64), tick=col("tick"),
                           position=np.array([r.get("position", [np.nan] * 2) for r in rows], dtype=float).reshape(-1, 2),
                           a_hat=a, centroid=np.array([r.get("centroid", [np.nan] * 2) for r in rows],
                                                     dtype=float).reshape(-1, 2),
                           mode=col("mode"), phase=np.array([PHASES.index(r["phase"]) if r.get("phase") in PHASES
                                                             else -1 for r in rows]),
                           used=[tuple(r.get("used", ())) for r in rows], lam_max=col("lam_max"),
                           lam_min=col("lam_min"), beta_norm=col("beta_norm"))

    def events(self, robot: int | None = None) -> list[dict]:
        """Robot events (mode changes, tours, rejected messages), each with ``robot`` and its ``stamp``."""
        robots = range(self.n) if robot is None else [robot]
        out = [e for i in robots for e in self.json(f"/robot/{i}/event")]
        return sorted(out, key=lambda e: (e.get("stamp", 0.0), e.get("robot", 0)))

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

    def faults(self) -> list[dict]:
        """Every network fault decision, as the receivers logged them (batches on /faults/<receiver>):
        dicts with t (true time, s), kind (flood or state), sender, receiver, seq, decision, delays."""
        out = []
        for topic in self.topics:
            if not topic.startswith("/faults/") or topic == "/faults/processes":
                continue
            for batch in self.json(topic):
                receiver = batch.get("receiver")
                for row in batch.get("decisions", []):
                    if isinstance(row, list) and len(row) == 6:
                        t, kind, sender, seq, decision, delays = row
                        out.append({"t": t, "kind": kind, "sender": sender, "receiver": receiver, "seq": seq,
                                    "decision": decision, "delays": delays})
        return sorted(out, key=lambda d: (d["t"], d["receiver"]))

    def process_faults(self) -> list[dict]:
        """Pauses, resumes, crashes and restarts of robot processes: kind, robot, t (true time, s), pid."""
        return self.json("/faults/processes")

    def world_log(self) -> list[dict]:
        return self.json("/world/log")

    def status(self) -> list[dict]:
        return self.json("/world/status")

    def final_status(self) -> dict | None:
        done = [s for s in self.status() if s.get("status") in ("done", "failed")]
        return done[-1] if done else None


def read_run(path: str | Path, *, check_crcs: bool = True) -> RunLog:
    """Read a run's MCAP file, whatever state it is in; ``damage`` says what could not be read."""
    path = Path(path)
    try:
        size = path.stat().st_size
        handle = path.open("rb")
    except OSError as exc:
        raise LogReadError(f"{path}: expected a readable MCAP file, got {exc.strerror or exc}") from None
    damage = Damage()
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    topic_schema: dict[str, str] = {}
    records: list[Record] = []
    metadata: dict[str, dict] = {}
    attachments: dict[str, bytes] = {}
    footer = False

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = record.topic
            topic_schema[record.topic] = schemas.get(record.schema_id, "")
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id)
            if topic is not None:
                records.append(Record(topic, record.log_time, record.publish_time, record.sequence, record.data))

    with handle:
        try:
            reader = StreamReader(handle, emit_chunks=True, validate_crcs=False)
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=check_crcs)
                    except (CRCValidationError, McapError, zlib.error, ValueError, RuntimeError) as exc:
                        damage.corrupt_chunks.append(
                            f"chunk {damage.chunks_read + len(damage.corrupt_chunks)} with messages from "
                            f"{record.message_start_time} to {record.message_end_time} (ns): {exc}")
                        continue
                    damage.chunks_read += 1
                    for r in inner:
                        take(r)
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):  # (the mcap reader does not expose attachment CRCs)
                    attachments[record.name] = record.data
                elif isinstance(record, Footer):
                    footer = True
                elif isinstance(record, DataEnd):
                    pass
                else:
                    take(record)
        except McapError as exc:
            damage.error = f"{type(exc).__name__}: {exc}"
        except (EOFError, ValueError, OSError) as exc:
            damage.error = f"{type(exc).__name__}: {exc}"
    if not schemas and not records and not metadata:
        raise LogReadError(f"{path}: not an MCAP log of a run ({damage.error or 'no records'})")
    damage.truncated = not footer
    return RunLog(path, records, topic_schema, metadata, attachments, damage, size)
