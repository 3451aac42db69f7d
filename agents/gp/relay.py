"""How samples travel between GP robots: which ones a robot has already seen, and the queue it relays from.

A robot sends each sample it takes into its posterior (its own, or one a neighbour relayed) ``repeats``
times, in successive messages of at most ``per_message`` samples, the oldest first; a lost message then
costs nothing if a repeat or another path gets through. A receiver takes a sample once, by (origin,
serial). Both structures are immutable values of bounded size: a queue of at most ``QUEUE_MAX`` entries
(the oldest dropped past it) and, per origin, a window of the latest ``WINDOW`` serials (anything older
counts as seen).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

QUEUE_MAX = 2048
WINDOW = 512


@dataclass(frozen=True)
class Sample:
    """phi(x, y) = phi as measured by robot ``origin``, the ``serial``-th sample it took in."""

    x: float
    y: float
    phi: float
    origin: int
    serial: int


@dataclass(frozen=True)
class Seen:
    """Per origin, the serials seen above ``floor`` (every serial below it counts as seen)."""

    floor: Mapping[int, int] = field(default_factory=dict)
    recent: Mapping[int, frozenset[int]] = field(default_factory=dict)

    def has(self, origin: int, serial: int) -> bool:
        return serial < self.floor.get(origin, 0) or serial in self.recent.get(origin, frozenset())


def mark(seen: Seen, samples: Iterable[Sample]) -> Seen:
    """``seen`` with ``samples`` added, each origin's window cut to its latest ``WINDOW`` serials."""
    by_origin: dict[int, set[int]] = {}
    for s in samples:
        by_origin.setdefault(s.origin, set()).add(s.serial)
    if not by_origin:
        return seen
    floor, recent = dict(seen.floor), dict(seen.recent)
    for origin, serials in by_origin.items():
        kept = set(recent.get(origin, frozenset())) | serials
        if len(kept) > WINDOW:
            cut = sorted(kept)[-WINDOW]
            floor[origin] = max(floor.get(origin, 0), cut)
            kept = {s for s in kept if s >= cut}
        recent[origin] = frozenset(kept)
    return Seen(floor=floor, recent=recent)


def fresh(seen: Seen, samples: Iterable[Sample], robot: int) -> list[Sample]:
    """The samples not seen yet and not robot ``robot``'s own, each once, in order."""
    out, taken = [], set()
    for s in samples:
        key = (s.origin, s.serial)
        if s.origin != robot and key not in taken and not seen.has(*key):
            taken.add(key)
            out.append(s)
    return out


@dataclass(frozen=True)
class Outbox:
    """Samples still to be sent, oldest first, each with the number of sends it has left."""

    entries: tuple[tuple[Sample, int], ...] = ()


def queue(outbox: Outbox, samples: Iterable[Sample], *, repeats: int) -> Outbox:
    """``outbox`` with ``samples`` added at the back, cut to its newest ``QUEUE_MAX``."""
    entries = outbox.entries + tuple((s, repeats) for s in samples)
    return Outbox(entries[-QUEUE_MAX:])


def take(outbox: Outbox, per_message: int) -> tuple[list[Sample], Outbox]:
    """The samples of the next message (the oldest ``per_message``) and the outbox after it: each sent one
    has one send fewer, and goes to the back if it has any left, so that its repeat is not in the next
    message when others are waiting."""
    head, rest = outbox.entries[:per_message], outbox.entries[per_message:]
    again = tuple((s, left - 1) for s, left in head if left > 1)
    return [s for s, _ in head], Outbox(rest + again)
