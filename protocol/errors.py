"""The project's exceptions: one base class, subclasses that also inherit the builtin."""

from __future__ import annotations


def one_line(text: str) -> str:
    """``text`` as one printable line: a newline or another control character in what a user gave is
    shown escaped (``\\n``), so every error stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class RacError(Exception):
    """Base of every error this project raises on purpose."""


class Described(str):
    """A ``got`` that is already prose, shown without quotes."""


class ConfigError(RacError, ValueError):
    """A scenario file or override is invalid. The message names the key."""

    def __init__(self, key: str, expected: str, got: object) -> None:
        self.key = key
        self.expected = expected
        self.got = got
        shown = got if isinstance(got, Described) else repr(got)
        super().__init__(f"{key}: expected {expected}, got {shown}")


class WireError(RacError, ValueError):
    """A message on the wire could not be decoded or failed validation."""


class FieldDataError(RacError, ValueError):
    """A measured weighting-function file is missing, unreadable or malformed."""


class LogReadError(RacError, ValueError):
    """An MCAP log is missing, damaged or not one of ours."""


class RuntimeFailure(RacError, RuntimeError):
    """A process of a run failed or did not come up in time."""
