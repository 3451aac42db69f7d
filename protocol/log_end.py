"""A quick look at the end of a run's log: the recorder's summary of a finished log, read through its
index whatever the log's size, and the last log time still readable in a cut one."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

from protocol.errors import LogReadError, WireError
from protocol.log_records import RecorderSummary
from protocol.reading import (
    _FOOTER,
    _METADATA,
    _OP_LEN,
    MAGIC,
    LogFile,
    RawMessage,
    _Malformed,
    _string,
    _string_map,
    scan_log,
)
from protocol.wire import decode

_METADATA_INDEX = 0x0D
_FOOTER_BYTES = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


def finished_summary(path: str | Path) -> tuple[dict[str, str] | None, str | None]:
    """The ``recorder`` metadata of a finished log, read through its index, and what is wrong if it
    cannot be: no footer (never finished), a summary section whose CRC fails, no recorder metadata.
    Reads the footer and the summary section only, whatever the log's size."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            size = path.stat().st_size
            if size < len(MAGIC) * 2 + _FOOTER_BYTES:
                return None, f"{path} is too short to be a finished log ({size} bytes)"
            handle.seek(size - len(MAGIC) - _FOOTER_BYTES)
            tail = handle.read(_FOOTER_BYTES + len(MAGIC))
            op, length = _OP_LEN.unpack_from(tail, 0)
            if tail[-len(MAGIC) :] != MAGIC or op != _FOOTER or length != 20:
                return None, f"{path} has no footer: the recorder never finished it"
            summary_start, _offsets, crc = struct.unpack_from("<QQI", tail, 9)
            footer_at = size - len(MAGIC) - _FOOTER_BYTES
            if not 0 < summary_start <= footer_at:
                return None, f"{path} has no summary section"
            handle.seek(summary_start)
            section = handle.read(footer_at - summary_start)
            if crc != 0 and zlib.crc32(tail[: 9 + 16], zlib.crc32(section)) != crc:
                return None, f"{path}: the summary section's CRC does not match (the index or footer is damaged)"
            pos = 0
            while pos + 9 <= len(section):
                op, length = _OP_LEN.unpack_from(section, pos)
                content = section[pos + 9 : pos + 9 + length]
                pos += 9 + length
                if op != _METADATA_INDEX:
                    continue
                offset, record_length = struct.unpack_from("<QQ", content, 0)
                name, _ = _string(content, 16)
                if name != "recorder":
                    continue
                handle.seek(offset)
                record = handle.read(record_length)
                r_op, r_len = _OP_LEN.unpack_from(record, 0)
                if r_op != _METADATA or r_len + 9 != len(record):
                    return None, f"{path}: the recorder's metadata is not where the index says"
                meta_name, p = _string(record, 9)
                values, _ = _string_map(record, p)
                return values, None
    except (OSError, struct.error, _Malformed) as exc:
        return None, f"{path}: {exc}"
    return None, f"{path} holds no recorder summary"


def last_log_time(path: str | Path) -> int | None:
    """The log_time of the last message still readable in a (possibly cut) log, by a full pass."""
    last: list[int] = []

    def see(message: RawMessage, _log: LogFile) -> None:
        if not last or message.log_time > last[0]:
            last[:] = [message.log_time]

    try:
        scan_log(path, see)
    except LogReadError:
        return None
    return last[0] if last else None


def recorder_summary(path: str | Path) -> tuple[RecorderSummary | None, str | None]:
    """The recorder's summary of a finished log, strictly decoded, or why there is none."""
    values, problem = finished_summary(path)
    if values is None:
        return None, problem
    try:
        return decode(RecorderSummary, values.get("summary", "").encode(), None), None
    except WireError as exc:
        return None, f"the log's recorder summary does not decode ({exc})"
