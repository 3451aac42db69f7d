"""The MCAP recording format of a run, and its writer (``protocol.reading`` reads it back).

- One channel per key, topic = the key relative to ``rac/<run-id>`` (``/robot/3/state``), JSON whose
  jsonschema is generated from the record the topic carries (``protocol.keys.TOPICS``); Foxglove types
  keep their ``foxglove.*`` schema names.
- ``log_time`` = the recorder's receive time (Unix ns); ``publish_time`` = the sender's own clock
  (Unix ns, from the message header); ``sequence`` = the sender's sequence number on that key.
- Every payload is decoded with the record's strict decoder before it is written as received; one
  that does not decode, carries no valid header or lies outside the run is kept whole on
  ``/_recorder/rejected`` with the reason. Nothing is dropped.
- The header names the writer, ``rac <version>``; the first metadata record, ``rac``, the log format
  (``LOG_FORMAT``: it changes whenever a record's JSON does, and ``protocol.reading`` refuses a format
  it does not read, in one line naming both).
- Metadata ``run`` (run id, the recorder's start), ``scenario`` (resolved TOML and JSON), ``stop``
  and, at the end, ``recorder`` (a RecorderSummary: counts, per-sender sequence gaps). Attachments: the
  true field and the optimal reconstruction on the integration grid (``.npy``), and ``basis.json``.
- Chunks and the data section carry CRCs; the summary section its own (the footer's).

A lockstep run can be written in the same format: its true time 0 is ``LOCKSTEP_EPOCH_NS``.
"""

from __future__ import annotations

import io
from collections import defaultdict
from dataclasses import dataclass, field
from typing import IO, Any, Protocol

import numpy as np
from mcap.writer import CompressionType, Writer

from protocol.errors import WireError
from protocol.keys import REJECTED_TOPIC, TOPICS, Keys, Topic, decode_topic, schema_name, topic_of
from protocol.log_records import (
    RecorderSummary,
    RejectedPayload,
    RunContext,
    SequenceCounts,
)
from protocol.schema import schema_bytes
from protocol.transport import Envelope
from protocol.version import LOG_FORMAT, VERSION
from protocol.wire import Limits, encode

PROFILE = "rac"
WRITER = f"rac {VERSION}"
LOCKSTEP_EPOCH_NS = 946_684_800 * 10**9  # 2000-01-01T00:00:00Z: true time 0 of a lockstep run's log


class LogSink(Protocol):
    """Where a run's records go: an MCAP file, an in-memory analysis, or both."""

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None: ...


@dataclass
class SequenceTracker:
    """Per-topic sequence bookkeeping: gaps (missing numbers), duplicates and reorderings."""

    last: dict[str, int] = field(default_factory=dict)
    before_join: dict[str, int] = field(default_factory=dict)
    gaps: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    duplicates: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    reordered: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    restarts: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def see(self, topic: str, seq: int) -> None:
        last = self.last.get(topic)
        if last is None:
            if seq > 0:
                self.before_join[topic] = seq
            self.last[topic] = seq
        elif seq == last + 1:
            self.last[topic] = seq
        elif seq > last + 1:
            self.gaps[topic] += seq - last - 1
            self.last[topic] = seq
        elif seq == last:
            self.duplicates[topic] += 1
        elif seq == 0:  # a restarted process numbers from zero again
            self.restarts[topic] += 1
            self.last[topic] = 0
        else:
            self.reordered[topic] += 1
            self.gaps[topic] = max(0, self.gaps[topic] - 1)  # it was counted missing; it came late

    def counts(self) -> SequenceCounts:
        return SequenceCounts(
            last=dict(self.last),
            gaps={k: v for k, v in self.gaps.items() if v},
            total_gaps=sum(self.gaps.values()),
            before_join=dict(self.before_join),
            duplicates={k: v for k, v in self.duplicates.items() if v},
            reordered={k: v for k, v in self.reordered.items() if v},
            restarts={k: v for k, v in self.restarts.items() if v},
        )


def topic_schema(kind: Any) -> tuple[str, bytes]:
    """The schema of the channels carrying ``kind``: its name (``rac.RobotState``, ``foxglove.Grid``) and its
    JSON Schema as bytes. The log and the live view (``world.nodes.live``) both register it this way."""
    name = schema_name(kind)
    return name, schema_bytes(kind, name)


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array, dtype="<f8"), allow_pickle=False)
    return buf.getvalue()


class RunLogWriter:
    """Writes one run's traffic into an MCAP file (zstd chunks; chunk, data and summary CRCs on).

    Write errors (a full disk, EIO) propagate as OSError from whichever call met them; the caller
    decides what the run does about it. ``flushed_until_ns`` is the log_time up to which everything
    written is on disk (as far as the OS is concerned) after the last successful ``flush``.
    """

    def __init__(
        self,
        stream: IO[bytes],
        *,
        limits: Limits | None = None,
        chunk_size: int = 512 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        topics: tuple[Topic, ...] = TOPICS,
    ) -> None:
        self.limits = limits
        self.topics = topics  # the run's (its algorithm's records: protocol.keys.topics_for)
        self.writer = Writer(
            stream, chunk_size=chunk_size, compression=compression, enable_crcs=True, enable_data_crcs=True
        )
        self.writer.start(profile=PROFILE, library=WRITER)
        self.writer.add_metadata("rac", {"log_format": str(LOG_FORMAT), "writer": WRITER})
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.sequences = SequenceTracker()
        self.counts: dict[str, int] = defaultdict(int)
        self.bytes = 0
        self.rejected = 0
        self.last_log_time: int | None = None
        self.flushed_until_ns: int | None = None
        self._finished = False

    def _channel(self, topic: str, kind: Any) -> int:
        channel = self.channels.get(topic)
        if channel is None:
            name, data = topic_schema(kind)
            sid = self.schemas.get(name)
            if sid is None:
                sid = self.writer.register_schema(name=name, encoding="jsonschema", data=data)
                self.schemas[name] = sid
            channel = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self.channels[topic] = channel
        return channel

    def write(self, env: Envelope, keys: Keys) -> None:
        """A received message: decoded with its topic's record to check it, then written as received."""
        topic = keys.topic(env.key)
        reason = None
        if topic is None or topic_of(topic, self.topics) is None or topic == REJECTED_TOPIC:
            reason = "not a topic of this run"
        elif env.seq is None or env.stamp_ns is None or env.seq < 0 or env.stamp_ns <= 0:
            reason = "no valid header (sequence number and stamp)"
        elif self.limits is None:
            reason = "received before the recorder knew the run's limits"
        else:
            try:
                decode_topic(topic, env.payload, self.limits, self.topics)
            except WireError as exc:
                reason = str(exc)
        if reason is not None:
            self.reject(env, reason)
            return
        assert topic is not None and env.seq is not None and env.stamp_ns is not None
        found = topic_of(topic, self.topics)
        assert found is not None
        self._add(
            topic, found[0].kind, env.payload, log_time=env.received_ns, publish_time=env.stamp_ns, sequence=env.seq
        )

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        """A record of our own making (a lockstep run's, for one): encoded and written."""
        found = topic_of(topic, self.topics)
        if found is None:
            raise ValueError(f"{topic} is not a topic of a run")
        self._add(topic, found[0].kind, encode(record), log_time=log_time, publish_time=publish_time, sequence=sequence)

    def _add(self, topic: str, kind: Any, payload: bytes, *, log_time: int, publish_time: int, sequence: int) -> None:
        self.writer.add_message(
            channel_id=self._channel(topic, kind),
            log_time=log_time,
            data=payload,
            publish_time=publish_time,
            sequence=sequence & 0xFFFFFFFF,
        )
        self.sequences.see(topic, sequence)
        self.counts[topic] += 1
        self.bytes += len(payload)
        self.last_log_time = log_time

    def reject(self, env: Envelope, reason: str) -> None:
        self.rejected += 1
        record = RejectedPayload(
            key=env.key[:4096], reason=reason[:1000], payload=env.payload, seq=env.seq, stamp_ns=env.stamp_ns
        )
        self.writer.add_message(
            channel_id=self._channel(REJECTED_TOPIC, RejectedPayload),
            log_time=env.received_ns,
            publish_time=env.received_ns,
            sequence=self.rejected,
            data=encode(record),
        )

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def attachment(self, name: str, media_type: str, data: bytes, *, unix_ns: int) -> None:
        self.writer.add_attachment(create_time=unix_ns, log_time=unix_ns, name=name, media_type=media_type, data=data)

    def context(self, scenario_toml: str, scenario_json: str, context: RunContext | None, *, unix_ns: int) -> None:
        """The resolved scenario as metadata; the true field, the optimal reconstruction and the basis as
        attachments, when the world served them (``None``: the log goes without them)."""
        self.metadata("scenario", {"toml": scenario_toml, "json": scenario_json})
        if context is None:
            return
        self.attachment("phi.npy", "application/x-npy", npy_bytes(context.phi.array), unix_ns=unix_ns)
        self.attachment("phi_optimal.npy", "application/x-npy", npy_bytes(context.phi_optimal.array), unix_ns=unix_ns)
        self.attachment("basis.json", "application/json", encode(context.basis), unix_ns=unix_ns)

    def flush(self) -> None:
        """Close the chunk in progress and flush the file: a SIGKILL after this loses nothing before it."""
        self.writer.flush()
        self.flushed_until_ns = self.last_log_time

    def summary(
        self, status: str = "recording", *, error: str | None = None, path: str | None = None
    ) -> RecorderSummary:
        return RecorderSummary(
            status=status,
            messages=sum(self.counts.values()),
            bytes=self.bytes,
            rejected=self.rejected,
            per_topic=dict(self.counts),
            sequences=self.sequences.counts(),
            error=error,
            flushed_until_ns=self.flushed_until_ns,
            path=path,
        )

    def finish(self, *, path: str | None = None) -> RecorderSummary:
        """The summary metadata, the index and the footer. Raises OSError if the disk refuses them."""
        summary = self.summary("finished", path=path)
        if not self._finished:
            self._finished = True
            self.writer.add_metadata("recorder", {"summary": encode(summary).decode()})
            self.writer.finish()
        return summary


class Tee:
    """A sink that hands every record to several sinks."""

    def __init__(self, *sinks: LogSink) -> None:
        self.sinks = sinks

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        for sink in self.sinks:
            sink.add(topic, record, log_time=log_time, publish_time=publish_time, sequence=sequence)
