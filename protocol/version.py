"""The one place the package's version is written (``pyproject.toml`` reads it, ``rac --version`` prints
it, every log's MCAP header names it), and the version of the log format."""

from __future__ import annotations

from protocol.errors import LogReadError

VERSION = "0.2.0"

LOG_FORMAT = 2
"""The format of a run's log: it changes whenever a record's JSON does. 1: rac 0.1 (points as tuples,
nulls, the events a tagged union on ``event``); 2: schemas Foxglove and Lichtblick read (rac 0.2)."""


def refuse_format(path: object, found: int, writer: str) -> None:
    """LogReadError, in one line naming both formats, unless ``found`` (-1: none said) is the format this rac
    reads; ``writer`` is the log's writer, ``path`` the log."""
    if found == LOG_FORMAT:
        return
    writer = "".join(c if c.isprintable() else "?" for c in writer[:60]) or "an unnamed writer"
    shown = f"format {found}" if found >= 0 else "a format it does not name"
    advice = (
        "record the run again, or read it with the rac that wrote it"
        if 0 <= found < LOG_FORMAT
        else "read it with a rac that reads its format"
    )
    raise LogReadError(
        f"{path}: a rac log in {shown} (written by {writer}); rac {VERSION} reads log format {LOG_FORMAT}: {advice}"
    )
