"""The MCAP recording format of a run.

- One channel per key, topic = the key relative to ``rac/<run-id>`` (``/robot/3/state``), JSON with a
  jsonschema; Foxglove types use their ``foxglove.*`` schema names.
- ``log_time`` = the recorder's receive time (Unix ns); ``publish_time`` = the sender's own clock
  (Unix ns, from the message header); ``sequence`` = the sender's sequence number on that key.
- Payloads that are not JSON, or carry no valid header, are kept whole on ``/_recorder/rejected``
  (base64) with the reason; nothing is dropped.
- Metadata ``run`` (run id, the recorder's start), ``scenario`` (resolved TOML and JSON) and, at the
  end, ``recorder`` (counts, per-sender sequence gaps). Attachments: the true field and the optimal
  reconstruction on the integration grid (``.npy``), and the basis (JSON).
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from dataclasses import dataclass, field
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from protocol.keys import Keys
from protocol.transport import Envelope

PROFILE = "rac"
REJECTED_TOPIC = "/_recorder/rejected"


def _obj(props: dict[str, Any], required: list[str] | None = None) -> dict:
    return {"type": "object", "properties": props, "required": required or list(props)}


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_VEC = {"type": "array", "items": _NUM}
_IDS = {"type": "array", "items": _INT}

SCHEMAS: dict[str, dict] = {
    "rac.Observation": _obj({"robot": _INT, "seq": _INT, "stamp": _NUM, "tick": _INT, "position": _VEC,
                             "samples": {"type": "array", "items": _VEC}, "neighbours": _IDS}),
    "rac.RobotState": _obj({"robot": _INT, "seq": _INT, "stamp": _NUM, "tick": _INT, "position": _VEC,
                            "a_hat": {"type": "string", "contentEncoding": "base64",
                                      "description": "little-endian float64 parameters a_hat_i (m)"}, "mode": _INT, "phase": _STR, "used": _IDS, "centroid": _VEC,
                            "lam_max": _NUM, "lam_min": _NUM, "beta_norm": _NUM, "mass": _NUM}),
    "rac.Flood": _obj({"robot": _INT, "seq": _INT, "stamp": _NUM, "modes": _IDS}),
    "rac.Command": _obj({"robot": _INT, "seq": _INT, "stamp": _NUM, "tick": _INT, "velocity": _VEC}),
    "rac.Event": _obj({"robot": _INT, "seq": _INT, "stamp": _NUM, "event": _STR, "data": {"type": "object"}}),
    "rac.Truth": _obj({"t": _NUM, "tick": _INT, "cost": _NUM, "positions": {"type": "array"}},
                      ["t", "tick", "cost"]),
    "rac.Status": _obj({"status": _STR, "t": _NUM}, ["status"]),
    "rac.Control": {"type": "object"},
    "rac.FaultDecisions": _obj({"receiver": _INT, "decisions": {
        "type": "array", "description": "[true time, kind, sender, seq, decision, delays] per message",
        "items": {"type": "array"}}}),
    "rac.ProcessFault": _obj({"kind": _STR, "robot": _INT, "t": _NUM}),
    "rac.Rejected": _obj({"key": _STR, "reason": _STR, "payload_base64": _STR}),
    "rac.Unknown": {"type": "object"},
    "foxglove.SceneUpdate": _obj({"deletions": {"type": "array"}, "entities": {"type": "array"}}),
    "foxglove.Grid": _obj({"timestamp": {"type": "object"}, "frame_id": _STR, "pose": {"type": "object"},
                           "column_count": _INT, "cell_size": {"type": "object"}, "row_stride": _INT,
                           "cell_stride": _INT, "fields": {"type": "array"},
                           "data": {"type": "string", "contentEncoding": "base64"}}),
    "foxglove.Log": _obj({"timestamp": {"type": "object"}, "level": _INT, "message": _STR, "name": _STR,
                          "file": _STR, "line": _INT}),
}


def schema_for(topic: str) -> str:
    """The schema name of a topic (``/robot/3/state`` -> ``rac.RobotState``)."""
    parts = topic.strip("/").split("/")
    if parts[0] == "robot" and len(parts) == 3:
        return {"state": "rac.RobotState", "flood": "rac.Flood", "cmd": "rac.Command",
                "event": "rac.Event"}.get(parts[2], "rac.Unknown")
    if parts[0] == "world" and len(parts) >= 2:
        return {"obs": "rac.Observation", "truth": "rac.Truth", "status": "rac.Status",
                "log": "foxglove.Log"}.get(parts[1], "rac.Unknown")
    if parts[0] == "viz" and len(parts) == 2:
        return "foxglove.SceneUpdate" if parts[1] == "scene" else "foxglove.Grid"
    if parts[0] == "control":
        return "rac.Control"
    if parts[0] == "faults":
        return "rac.ProcessFault" if parts[-1] == "processes" else "rac.FaultDecisions"
    return "rac.Unknown"


def topic_of(keys: Keys, key: str) -> str | None:
    prefix = keys.prefix + "/"
    return "/" + key[len(prefix):] if key.startswith(prefix) else None


@dataclass
class SequenceTracker:
    """Per-topic sequence bookkeeping: gaps (missing numbers), duplicates and reorderings."""

    last: dict[str, int] = field(default_factory=dict)
    before_join: dict[str, int] = field(default_factory=dict)  # sent before we subscribed: not a loss
    gaps: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    duplicates: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    reordered: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    restarts: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # a sender's numbering began again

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

    def summary(self) -> dict[str, Any]:
        return {"gaps": {k: v for k, v in self.gaps.items() if v}, "total_gaps": sum(self.gaps.values()),
                "before_join": dict(self.before_join),
                "duplicates": {k: v for k, v in self.duplicates.items() if v},
                "reordered": {k: v for k, v in self.reordered.items() if v},
                "restarts": {k: v for k, v in self.restarts.items() if v}}


class RunLogWriter:
    """Writes one run's traffic into an MCAP file (zstd chunks, CRCs on)."""

    def __init__(self, stream: IO[bytes], keys: Keys, *, chunk_size: int = 512 * 1024) -> None:
        self.keys = keys
        self.writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True)
        self.writer.start(profile=PROFILE, library="rac")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.sequences = SequenceTracker()
        self.counts: dict[str, int] = defaultdict(int)
        self.bytes = 0
        self.rejected = 0
        self._finished = False

    def _channel(self, topic: str, schema: str) -> int:
        channel = self.channels.get(topic)
        if channel is None:
            sid = self.schemas.get(schema)
            if sid is None:
                sid = self.writer.register_schema(name=schema, encoding="jsonschema",
                                                  data=json.dumps(SCHEMAS[schema]).encode())
                self.schemas[schema] = sid
            channel = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self.channels[topic] = channel
        return channel

    def write(self, env: Envelope) -> None:
        topic = topic_of(self.keys, env.key)
        reason = None
        if topic is None:
            reason = "key outside the run"
        elif env.seq is None or env.stamp_ns is None or env.seq < 0 or env.stamp_ns < 0:
            reason = "no valid header (sequence number and stamp)"
        else:
            try:
                json.loads(env.payload)
            except (UnicodeDecodeError, ValueError, RecursionError):
                reason = "payload is not JSON"
        if reason is not None:
            self.reject(env, reason)
            return
        assert topic is not None and env.seq is not None and env.stamp_ns is not None
        self.writer.add_message(channel_id=self._channel(topic, schema_for(topic)), log_time=env.received_ns,
                                data=env.payload, publish_time=env.stamp_ns, sequence=env.seq & 0xFFFFFFFF)
        self.sequences.see(topic, env.seq)
        self.counts[topic] += 1
        self.bytes += len(env.payload)

    def reject(self, env: Envelope, reason: str) -> None:
        self.rejected += 1
        record = {"key": env.key, "reason": reason, "payload_base64": base64.b64encode(env.payload).decode(),
                  "seq": env.seq, "stamp_ns": env.stamp_ns}
        self.writer.add_message(channel_id=self._channel(REJECTED_TOPIC, "rac.Rejected"),
                                log_time=env.received_ns, publish_time=env.received_ns, sequence=self.rejected,
                                data=json.dumps(record).encode())

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def attachment(self, name: str, media_type: str, data: bytes, *, unix_ns: int) -> None:
        self.writer.add_attachment(create_time=unix_ns, log_time=unix_ns, name=name, media_type=media_type,
                                   data=data)

    def flush(self) -> None:
        """Close the chunk in progress and flush the file: a SIGKILL after this loses nothing before it."""
        self.writer.flush()

    def summary(self) -> dict[str, Any]:
        return {"messages": sum(self.counts.values()), "bytes": self.bytes, "rejected": self.rejected,
                "per_topic": dict(self.counts), **self.sequences.summary()}

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            self.writer.add_metadata("recorder", {"summary": json.dumps(self.summary())})
            self.writer.finish()
