"""Reading a run's MCAP log back (``protocol.recording`` writes it), whatever state it is in.

One streaming pass over the file's records, block by block, so memory stays bounded by the largest
chunk however long the log: every chunk is decompressed and its CRC checked on its own, so a damaged
chunk is reported and skipped; a file cut short (a killed recorder) yields everything up to its last
complete chunk, with a note of what is missing; the data section's CRC and the summary section's (the
footer's) are checked too, so a damaged index or footer is seen. The pass reads the MCAP records itself
(https://mcap.dev/spec) rather than through the mcap library's readers, to check attachment and
section CRCs, to recover channels from the summary section when the chunk declaring them is lost, and
to say at which byte a file stops being readable. The tests check it against the library.

Messages are handed to a callback as raw bytes with their channel's topic; decoding them into records
is the caller's business (``protocol.keys.decode_topic``), with every failure counted.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from protocol.errors import LogReadError
from protocol.files import open_regular
from protocol.version import refuse_format

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "rac"

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_ATTACHMENT, _METADATA, _DATA_END = 0x09, 0x0C, 0x0F
_RECORD_NAMES = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message index",
    0x08: "chunk index",
    0x09: "attachment",
    0x0A: "attachment index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata index",
    0x0E: "summary offset",
    0x0F: "data end",
}
_OP_LEN = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start and end time, uncompressed size and CRC
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
MAX_RECORD = 1 << 30  # a record claiming more than this is damage, not data
MAX_HELD = 200_000  # messages held back while their channel is unknown (recovered from the summary)


@dataclass(frozen=True)
class RawMessage:
    """One message as stored: its topic and schema name, times (Unix ns), sequence and payload."""

    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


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
    section_crcs: list[str] = field(default_factory=list)  # data section or summary CRC mismatches
    undecodable: dict[str, int] = field(default_factory=dict)  # topic -> records that did not decode
    undecodable_examples: list[str] = field(default_factory=list)  # the first few reasons

    @property
    def ok(self) -> bool:
        return not (
            self.truncated
            or self.corrupt_chunks
            or self.error
            or self.corrupt_attachments
            or self.unknown_channel_messages
            or self.section_crcs
            or self.undecodable
        )

    def note_undecodable(self, topic: str, reason: str) -> None:
        self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
        if len(self.undecodable_examples) < 5:
            self.undecodable_examples.append(f"{topic}: {reason[:200]}")

    def describe(self) -> str:
        if self.ok:
            return f"intact ({self.chunks_read} chunks, CRCs checked)"
        parts = []
        if self.truncated:
            parts.append(
                f"truncated: no footer, {self.chunks_read} complete chunks read"
                + (f" ({self.error})" if self.error else "")
            )
        elif self.error:
            parts.append(f"unreadable after byte {self.bytes_read}, {self.chunks_read} chunks read ({self.error})")
        parts += [f"corrupt chunk skipped: {c}" for c in self.corrupt_chunks]
        parts += [f"corrupt attachment skipped: {a}" for a in self.corrupt_attachments]
        parts += self.section_crcs
        if self.unknown_channel_messages:
            parts.append(f"{self.unknown_channel_messages} messages on channels declared in lost chunks skipped")
        if self.undecodable:
            total = sum(self.undecodable.values())
            topics = ", ".join(f"{t} ({k})" for t, k in sorted(self.undecodable.items())[:6])
            more = ", ..." if len(self.undecodable) > 6 else ""
            parts.append(f"{total} records could not be read (topics {topics}{more})")
        return "; ".join(parts)


@dataclass
class LogFile:
    """What a pass found besides the messages."""

    path: Path
    profile: str = ""
    library: str = ""  # the writer: "rac 0.2.0" (rac 0.1 wrote "rac")
    log_format: int | None = None  # from the ``rac`` metadata record
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    damage: Damage = field(default_factory=Damage)
    file_bytes: int = 0
    messages: int = 0
    footer: bool = False


class _Malformed(ValueError):
    """A record's content does not parse."""


def _string(buf: memoryview | bytes, pos: int) -> tuple[str, int]:
    (length,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + length
    if end > len(buf):
        raise _Malformed("a string runs past its record")
    return bytes(buf[pos + 4 : end]).decode("utf-8", errors="replace"), end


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
    """One pass over a file: records in, messages out through ``emit``."""

    def __init__(self, log: LogFile, emit: Callable[[RawMessage, LogFile], None], check_crcs: bool) -> None:
        self.log = log
        self.emit = emit
        self.check_crcs = check_crcs
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, int]] = {}  # id -> (topic, schema id)
        self.held: list[tuple[int, int, int, int, bytes]] = []  # messages of channels not yet known
        self.in_summary = False  # past the data end record

    def schema(self, content: memoryview | bytes) -> None:
        (sid,) = _U16.unpack_from(content, 0)
        name, _ = _string(content, 2)
        self.schemas.setdefault(sid, name)

    def channel(self, content: memoryview | bytes) -> None:
        cid, sid = struct.unpack_from("<HH", content, 0)
        topic, _ = _string(content, 4)
        self.channels.setdefault(cid, (topic, sid))

    def message(self, channel: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> None:
        if self.log.log_format is None and self.log.profile == PROFILE:  # a writer always names it first
            self.log.log_format = -1
            refuse_format(self.log.path, -1, self.log.library)
        known = self.channels.get(channel)
        if known is None:
            if len(self.held) < MAX_HELD:
                self.held.append((channel, sequence, log_time, publish_time, data))
            else:
                self.log.damage.unknown_channel_messages += 1
            return
        self.log.messages += 1
        self.emit(
            RawMessage(known[0], self.schemas.get(known[1], ""), log_time, publish_time, sequence, data), self.log
        )

    def release_held(self) -> None:
        """Messages whose channel only the summary section declared; the rest are lost."""
        for channel, sequence, log_time, publish_time, data in self.held:
            if channel in self.channels:
                self.message(channel, sequence, log_time, publish_time, data)
            else:
                self.log.damage.unknown_channel_messages += 1
        self.held = []

    def chunk(self, content: memoryview, index: int) -> None:
        start_ns, end_ns, size, crc = _CHUNK_HEAD.unpack_from(content, 0)
        try:
            if size > MAX_RECORD:
                raise _Malformed(f"it claims {size} bytes uncompressed")
            compression, p = _string(content, _CHUNK_HEAD.size)
            (length,) = _U64.unpack_from(content, p)
            if p + 8 + length > len(content):
                raise _Malformed("its records run past the chunk")
            data = _decompress(compression, content[p + 8 : p + 8 + length], size)
            if len(data) != size:
                raise _Malformed(f"decompressed to {len(data)} bytes, expected {size}")
            if self.check_crcs and crc != 0 and zlib.crc32(data) != crc:
                raise _Malformed(f"CRC mismatch: expected {crc:#010x}, got {zlib.crc32(data):#010x}")
            found = self._chunk_records(data)
        except (_Malformed, struct.error, zlib.error, RuntimeError, ValueError, MemoryError) as exc:
            self.log.damage.corrupt_chunks.append(
                f"chunk {index} with messages from {start_ns} to {end_ns} (ns): {exc}"
            )
            return
        self.log.damage.chunks_read += 1
        for record in found:
            self.message(*record)

    def _chunk_records(self, data: bytes) -> list[tuple[int, int, int, int, bytes]]:
        """A chunk's messages, parsed whole before any is emitted: a chunk is good or skipped."""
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
                found.append((channel, sequence, log_time, publish_time, data[start + _MESSAGE_HEAD.size : stop]))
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
        if p + 8 + length + 4 > len(content):
            raise _Malformed("its data runs past the record")
        data = bytes(content[p + 8 : p + 8 + length])
        (crc,) = _U32.unpack_from(content, p + 8 + length)
        if self.check_crcs and crc != 0 and zlib.crc32(content[: p + 8 + length]) != crc:
            self.log.damage.corrupt_attachments.append(f"{name}: CRC mismatch")
            return
        self.log.attachments[name] = data

    def metadata_record(self, content: memoryview) -> None:
        name, p = _string(content, 0)
        values, _ = _string_map(content, p)
        self.log.metadata[name] = values
        if name == "rac" and self.log.profile == PROFILE and self.log.log_format is None:
            text = values.get("log_format", "")
            found = int(text) if text.isascii() and text.isdigit() and len(text) < 6 else -1
            self.log.log_format = found
            refuse_format(self.log.path, found, values.get("writer", self.log.library))

    def header(self, content: memoryview) -> None:
        self.log.profile, p = _string(content, 0)
        self.log.library, _ = _string(content, p)
        if self.log.profile == PROFILE and self.log.library == "rac":  # rac 0.1 named no version
            refuse_format(self.log.path, 1, "rac 0.1")


class _Crc:
    """A running CRC-32 over a span of the file."""

    def __init__(self) -> None:
        self.value = 0

    def update(self, data: bytes | memoryview) -> None:
        self.value = zlib.crc32(data, self.value)


def _scan(handle: BinaryIO, size: int, state: _Pass) -> None:
    """Walk the top-level records after the magic; stop at the footer or at the first unreadable record."""
    damage = state.log.damage
    data_crc = _Crc()
    data_crc.update(MAGIC)
    try:
        _walk(handle, size, state, data_crc)
    finally:
        if state.in_summary and damage.error:
            damage.error = f"the summary section (the index) is damaged: {damage.error}"


def _walk(handle: BinaryIO, size: int, state: _Pass, data_crc: _Crc) -> None:
    damage = state.log.damage
    pos, chunks = len(MAGIC), 0
    summary_crc: _Crc | None = None  # from the data end record on
    while True:
        damage.bytes_read = pos
        if pos >= size:
            damage.error = f"the file ends at byte {size} without a footer"
            return
        head = handle.read(9)
        if len(head) < 9:
            damage.error = f"the file ends inside a record header at byte {pos}"
            return
        op, length = _OP_LEN.unpack(head)
        name = _RECORD_NAMES.get(op, f"unknown (opcode {op:#x})")
        name = f"{'an' if name[:1] in 'aeiou' else 'a'} {name}"
        stop = pos + 9 + length
        if stop > size or length > MAX_RECORD:
            damage.error = (
                f"the file ends inside {name} record at byte {pos}: "
                f"{max(0, size - pos - 9)} of its {length} bytes present"
            )
            return
        content = memoryview(handle.read(length))
        if len(content) < length:
            damage.error = f"the file ends inside {name} record at byte {pos}"
            return
        if op == _FOOTER:
            _footer(content, head, summary_crc, state)
            damage.bytes_read = stop
            return
        if summary_crc is not None:
            summary_crc.update(head)
            summary_crc.update(content)
        try:
            if op == _CHUNK:
                state.chunk(content, chunks)
                chunks += 1
            elif op == _MESSAGE:
                channel, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(content, 0)
                state.message(channel, sequence, log_time, publish_time, bytes(content[_MESSAGE_HEAD.size :]))
            elif op == _SCHEMA:
                state.schema(content)
            elif op == _CHANNEL:
                state.channel(content)
            elif op == _METADATA:
                state.metadata_record(content)
            elif op == _ATTACHMENT:
                state.attachment(content)
            elif op == _HEADER:
                state.header(content)
            elif op == _DATA_END:
                (crc,) = _U32.unpack_from(content, 0)
                if state.check_crcs and crc != 0 and crc != data_crc.value:
                    damage.section_crcs.append(
                        f"data section CRC mismatch: expected {crc:#010x}, got {data_crc.value:#010x}"
                    )
                summary_crc = _Crc()
                state.in_summary = True
        except (_Malformed, struct.error) as exc:
            damage.error = f"cannot read {name} record at byte {pos}: {exc}"
            return
        if summary_crc is None:
            data_crc.update(head)
            data_crc.update(content)
        pos = stop


def _footer(content: memoryview, head: bytes, summary_crc: _Crc | None, state: _Pass) -> None:
    damage = state.log.damage
    state.log.footer = True
    try:
        summary_start, summary_offset_start, crc = struct.unpack_from("<QQI", content, 0)
    except struct.error:
        damage.section_crcs.append("the footer is shorter than it should be")
        return
    if summary_crc is None or not state.check_crcs or crc == 0 or summary_start == 0:
        return
    summary_crc.update(head)
    summary_crc.update(content[:16])
    if summary_crc.value != crc:
        damage.section_crcs.append(
            f"summary section CRC mismatch: expected {crc:#010x}, got {summary_crc.value:#010x}"
            " (the index or footer is damaged)"
        )


class _Enough(Exception):
    """``probe_log`` has what it wanted: the records before the first message."""


def probe_log(path: str | Path) -> LogFile:
    """The log's header and the records before its first message: enough to know it is a rac log in the
    format this version reads (LogReadError, else), without reading it all."""

    def stop(message: RawMessage, log: LogFile) -> None:
        raise _Enough

    return scan_log(path, stop)


def scan_log(
    path: str | Path, on_message: Callable[[RawMessage, LogFile], None], *, check_crcs: bool = True
) -> LogFile:
    """One pass over a log, handing every readable message to ``on_message`` in file order, with what the
    pass has found so far (metadata and attachments come before a run's first message).

    Raises LogReadError when the file cannot be opened (or is not a regular file) or is not an MCAP file at
    all; any other damage is described in the result's ``damage``."""
    path = Path(path)
    try:
        handle = open_regular(path)
    except OSError as exc:
        raise LogReadError(f"{path}: expected a readable MCAP file, got {exc.strerror or exc}") from None
    with handle:
        try:
            size = os.fstat(handle.fileno()).st_size
            magic = handle.read(len(MAGIC))
        except OSError as exc:
            raise LogReadError(f"{path}: expected a readable MCAP file, got {exc.strerror or exc}") from None
        if not magic:
            raise LogReadError(f"{path}: expected an MCAP log of a run, got an empty file")
        if magic != MAGIC:
            if MAGIC.startswith(magic):
                raise LogReadError(f"{path}: expected an MCAP log of a run, got only {len(magic)} bytes of its magic")
            raise LogReadError(
                f"{path}: expected an MCAP log of a run, got a file that does not start with MCAP's "
                f"magic bytes (it starts with {magic!r})"
            )
        log = LogFile(path=path, file_bytes=size)
        state = _Pass(log, on_message, check_crcs)
        try:
            _scan(handle, size, state)
        except OSError as exc:
            log.damage.error = f"read error: {exc.strerror or exc}"
        except _Enough:
            return log
        state.release_held()
        # a pass stopped early by a damaged record, in a file that does end like an MCAP file, is not a
        # truncation: the footer is there, the pass could not reach it
        tail = b""
        if not log.footer and size >= 2 * len(MAGIC):
            try:
                handle.seek(size - len(MAGIC))
                tail = handle.read(len(MAGIC))
            except OSError:
                tail = b""
        log.damage.truncated = not log.footer and tail != MAGIC
        if log.footer:
            log.damage.error = ""
    if not log.profile and not log.messages and not log.metadata:
        raise LogReadError(
            f"{path}: expected an MCAP log of a run, got {size} bytes with no complete record: "
            f"{log.damage.error or 'no records'}"
        )
    if log.profile and log.profile != PROFILE:
        raise LogReadError(
            f"{path}: expected a rac run log, got an MCAP file of profile {log.profile!r} "
            f"(written by {log.library or 'an unknown library'})"
        )
    if log.profile == "" and "scenario" not in log.metadata:
        raise LogReadError(f"{path}: expected a rac run log, got an MCAP file without a rac header or scenario")
    log.topics = {topic: state.schemas.get(sid, "") for topic, sid in state.channels.values()}
    return log
