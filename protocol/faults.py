"""Fault injection at the receiver (Maelstrom's way: over TCP, kernel-level loss only becomes delay).

Every decision is a pure function of the seed and the message's identity (kind, sender, receiver,
sequence number) and, for partitions, of the true time, so the same scenario drops the same messages in
the lockstep runner and in processes, whatever order they arrive in. Models:

- Bernoulli loss;
- Gilbert-Elliott burst loss: a two-state chain per link and kind, stepped once per sequence number
  (good: delivered, bad: lost); mean loss L and mean burst length B give P(bad -> good) = 1 / B and
  P(good -> bad) = L / (1 - L) / B;
- delay: constant, uniform (mean +- jitter) or exponential; jitter reorders;
- duplication;
- partitions on a schedule: the ``members`` of a partition are cut off from everyone else;
- TDMA collisions: two neighbours' broadcasts reaching a robot within ``airtime`` of each other are both
  lost (``CollisionWindow``), so clock skew beyond the slot's guard time costs messages.

``ReceiverFaults`` is the one fault layer both runtimes put in front of a receiver, sans-IO: hand it a
message and the true time, deliver what it gives back now, ask it for the next due time, release what is
due then, and drain its decisions into the log.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import math
import struct
from dataclasses import dataclass, field
from typing import Any

from protocol.records import FaultDecision
from protocol.scenario import FaultsConfig

KINDS = ("flood", "state")


def unit(seed: int, label: str, *parts: int) -> float:
    """A uniform draw in [0, 1) determined by its arguments (BLAKE2b, 53 bits)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(struct.pack("<q", seed))
    h.update(label.encode())
    for p in parts:
        h.update(struct.pack("<q", p))
    return (int.from_bytes(h.digest(), "little") >> 11) / float(1 << 53)


@dataclass(frozen=True)
class Decision:
    delays: tuple[float, ...]  # one entry per copy delivered (none: lost)
    reason: str  # deliver | delay | duplicate | loss | burst-loss | partition

    @property
    def lost(self) -> bool:
        return not self.delays


DELIVER = Decision((0.0,), "deliver")


def gilbert_rates(mean_loss: float, burst_length: float) -> tuple[float, float]:
    """(P(good -> bad), P(bad -> good)) for a mean loss and mean burst length (messages)."""
    to_good = 1.0 / burst_length
    to_bad = min(1.0, mean_loss / (1.0 - mean_loss) * to_good) if mean_loss < 1 else 1.0
    return to_bad, to_good


@dataclass
class _Chain:
    states: list[bool] = field(default_factory=list)  # True = bad, indexed by sequence number


class FaultModel:
    """The network faults one receiver applies (or, in the lockstep runner, all receivers)."""

    def __init__(self, faults: FaultsConfig, seed: int) -> None:
        self.faults = faults
        self.seed = seed
        self._chains: dict[tuple[int, int, int], _Chain] = {}
        self._to_bad, self._to_good = gilbert_rates(faults.loss_rate, faults.burst_length)

    @property
    def active(self) -> bool:
        f = self.faults
        return (
            (f.loss != "none" and f.loss_rate > 0)
            or f.delay != "none"
            or f.duplicate_rate > 0
            or bool(f.partitions)
            or f.airtime > 0
        )

    def applies_to(self, kind: str) -> bool:
        return kind == "flood" or self.faults.scope == "robots"

    def decide(self, kind: str, sender: int, receiver: int, seq: int, t: float) -> Decision:
        """What happens to message ``seq`` of ``kind`` from ``sender`` at ``receiver``, arriving at true time t."""
        f = self.faults
        if not self.applies_to(kind) or t >= f.active_until:
            return DELIVER
        k = KINDS.index(kind)
        for part in f.partitions:
            if part.start <= t < part.end and ((sender in part.members) != (receiver in part.members)):
                return Decision((), "partition")
        if f.loss == "bernoulli" and unit(self.seed, "loss", k, sender, receiver, seq) < f.loss_rate:
            return Decision((), "loss")
        if f.loss == "gilbert" and f.loss_rate > 0 and self._bad(k, sender, receiver, seq):
            return Decision((), "burst-loss")
        delay = self._delay(k, sender, receiver, seq, 0)
        if f.duplicate_rate > 0 and unit(self.seed, "dup", k, sender, receiver, seq) < f.duplicate_rate:
            return Decision((delay, self._delay(k, sender, receiver, seq, 1)), "duplicate")
        return Decision((delay,), "delay" if delay > 0 else "deliver")

    def _delay(self, k: int, sender: int, receiver: int, seq: int, copy: int) -> float:
        f = self.faults
        if f.delay == "none":
            return 0.0
        if f.delay == "constant":
            return f.delay_mean
        u = unit(self.seed, "delay", k, sender, receiver, seq, copy)
        if f.delay == "uniform":
            return max(0.0, f.delay_mean + f.delay_jitter * (2.0 * u - 1.0))
        return -f.delay_mean * math.log1p(-u)  # exponential

    def _bad(self, k: int, sender: int, receiver: int, seq: int) -> bool:
        chain = self._chains.setdefault((k, sender, receiver), _Chain())
        states = chain.states
        while len(states) <= seq:
            i = len(states)
            u = unit(self.seed, "ge", k, sender, receiver, i)
            if i == 0:  # start in the stationary distribution
                states.append(u < self.faults.loss_rate)
            else:
                states.append(u < self._to_bad if not states[-1] else u >= self._to_good)
        return states[seq]


@dataclass
class _Held:
    sender: int
    seq: int
    t: float
    payload: object
    collided: bool = False


def network_fault_end(faults: FaultsConfig) -> float:
    """True time from which no network fault acts any more (the start of the fault-free tail)."""
    continuous = (
        (faults.loss != "none" and faults.loss_rate > 0)
        or faults.delay != "none"
        or faults.duplicate_rate > 0
        or faults.airtime > 0
    )
    end = faults.active_until if continuous else 0.0
    for part in faults.partitions:
        end = max(end, min(part.end, faults.active_until))
    return end


class CollisionWindow:
    """One receiver's TDMA radio: broadcasts are held for ``airtime``; two from different senders that
    arrive within ``airtime`` of each other are both lost. Feed with ``offer``, drain with ``release``."""

    def __init__(self, airtime: float) -> None:
        self.airtime = airtime
        self.held: list[_Held] = []

    def offer(self, sender: int, seq: int, t: float, payload: object) -> None:
        item = _Held(sender, seq, t, payload)
        for other in self.held:
            if other.sender != sender and abs(other.t - t) < self.airtime:
                other.collided = item.collided = True
        self.held.append(item)

    def release(self, now: float) -> list[tuple[int, int, object, bool]]:
        """(sender, seq, payload, lost) of every broadcast whose window has closed by ``now``."""
        done = [h for h in self.held if h.t + self.airtime <= now]
        self.held = [h for h in self.held if h.t + self.airtime > now]
        return [(h.sender, h.seq, h.payload, h.collided) for h in done]


class ReceiverFaults:
    """One receiver's network faults as a sans-IO layer.

    ``receive(kind, msg, t)`` decides the message's fate at true time t and returns the copies to deliver
    at once; delayed copies, and broadcasts held on the radio for their airtime, wait inside until
    ``release(t)`` returns them (``next_due()`` says when). Every decision, a collision included, is kept
    as a :class:`FaultDecision` until ``drain()``. Messages carry ``robot`` (the sender) and ``seq``.
    """

    def __init__(self, model: FaultModel, receiver: int) -> None:
        self.model = model
        self.receiver = receiver
        airtime = model.faults.airtime
        self.radio = CollisionWindow(airtime) if airtime > 0 else None
        self._pending: list[tuple[float, int, str, Any]] = []  # (due, order, what, message)
        self._order = itertools.count()
        self._decisions: list[FaultDecision] = []

    def applies_to(self, kind: str) -> bool:
        return self.model.active and self.model.applies_to(kind)

    def receive(self, kind: str, msg: Any, t: float) -> list[Any]:
        decision = self.model.decide(kind, msg.robot, self.receiver, msg.seq, t)
        self._decisions.append(
            FaultDecision(
                t=t,
                kind=kind,
                sender=msg.robot,
                receiver=self.receiver,
                seq=msg.seq,
                reason=decision.reason,
                delays=decision.delays,
            )
        )
        now = []
        for delay in decision.delays:
            if self.radio is not None and kind == "flood" and t < self.model.faults.active_until:
                self._push(t + delay, "air", msg)
            elif delay > 0:
                self._push(t + delay, "late", msg)
            else:
                now.append(msg)
        return now

    def _push(self, due: float, what: str, msg: Any) -> None:
        heapq.heappush(self._pending, (due, next(self._order), what, msg))

    def next_due(self) -> float | None:
        """The true time of the next held message's release, if any."""
        return self._pending[0][0] if self._pending else None

    def release(self, t: float) -> list[Any]:
        """Every held message due by ``t``, in due order; a broadcast that collided is dropped (and logged)."""
        out = []
        while self._pending and self._pending[0][0] <= t:
            due, _, what, msg = heapq.heappop(self._pending)
            if what == "late":
                out.append(msg)
            elif what == "air":
                assert self.radio is not None
                self.radio.offer(msg.robot, msg.seq, due, msg)
                self._push(due + self.radio.airtime, "window", None)
            else:  # a radio window closes
                assert self.radio is not None
                for sender, seq, held, lost in self.radio.release(due + 1e-12):
                    if lost:
                        self._decisions.append(
                            FaultDecision(
                                t=due,
                                kind="flood",
                                sender=sender,
                                receiver=self.receiver,
                                seq=seq,
                                reason="collision",
                                delays=(),
                            )
                        )
                    else:
                        out.append(held)
        return out

    def drain(self) -> list[FaultDecision]:
        """The decisions made since the last drain, in order."""
        out, self._decisions = self._decisions, []
        return out
