"""The transport: a small interface injected into every process (httpx's habit), and an in-memory
implementation for tests. The Zenoh implementation lives in ``protocol.zenoh_transport``.

A transport moves opaque payloads between key expressions. Each message carries a 16-byte header
(the sender's sequence number and its own clock as Unix ns) beside the payload, so a receiver or the
recorder can count gaps and read the sender's clock without parsing the payload.

Callbacks (``deliver``, ``on_change``) may run on a transport thread: they must only hand the item
over (``AsyncInbox.deliver`` does that for asyncio code) and never call back into the transport.
"""

from __future__ import annotations

import abc
import asyncio
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.keys import key_matches

_HEADER = struct.Struct("<qq")


def pack_header(seq: int, stamp_ns: int) -> bytes:
    return _HEADER.pack(seq, stamp_ns)


def unpack_header(raw: bytes | None) -> tuple[int | None, int | None]:
    """(seq, stamp_ns), or (None, None) for a missing or malformed header."""
    if raw is None or len(raw) != _HEADER.size:
        return None, None
    return _HEADER.unpack(raw)


@dataclass(frozen=True)
class Envelope:
    key: str
    payload: bytes
    seq: int | None  # the sender's sequence number on this key, None if it sent no valid header
    stamp_ns: int | None  # the sender's clock, Unix ns
    received_ns: int  # when it arrived: the receiver's wall clock, Unix ns (buffered: see subscribe_buffered)
    routed_ns: int | None = None  # the router's timestamp of it (Unix ns), where the transport knows one

    @property
    def arrived_ns(self) -> int:
        """The one order of arrival across a process's subscriptions: the router's timestamp where there is
        one (it stamps every message it forwards, so messages from different senders compare), else the
        receipt. A process that falls behind its inbox still knows which message came first."""
        return self.routed_ns if self.routed_ns is not None else self.received_ns


Deliver = Callable[[Envelope], None]
TokenChange = Callable[[str, bool], None]  # (token key, alive)
Reply = tuple[bytes, int, int]  # payload, seq, stamp_ns: an answer to a query, like a repeated publication
Answer = Callable[[], Reply | None]


class Handle(abc.ABC):
    """A declared subscription, token or queryable; ``close`` undeclares it (idempotent)."""

    @abc.abstractmethod
    def close(self) -> None: ...


class Buffer(Handle):
    """A subscription whose messages wait, in arrival order, until the owner drains them: no thread hands
    them over one by one (on these machines each cross-thread hand-off and each wake-up of a loop costs
    50-200 us of CPU, more than decoding the message)."""

    @abc.abstractmethod
    def drain(self) -> list[Envelope]:
        """Every message waiting now, oldest first (possibly none). Never blocks."""


BUFFER_CAPACITY = 4096
"""Messages a buffer holds before its transport stops reading (back-pressure, never a silent drop)."""


class Transport(abc.ABC):
    @abc.abstractmethod
    def publish(self, key: str, payload: bytes, *, seq: int, stamp_ns: int) -> None: ...

    def advertise(self, key: str) -> None:  # noqa: B027 - optional, and doing nothing is a valid answer
        """Optional: prepare to publish on ``key`` (so the first publication pays no declaration)."""

    @abc.abstractmethod
    def subscribe(self, key_expr: str, deliver: Deliver) -> Handle: ...

    @abc.abstractmethod
    def subscribe_buffered(self, key_expr: str, *, capacity: int = BUFFER_CAPACITY) -> Buffer:
        """Like ``subscribe``, but messages wait in a buffer until drained. ``received_ns`` is still the
        arrival time (where the transport knows it), not the time of the drain."""

    @abc.abstractmethod
    def declare_token(self, key: str) -> Handle:
        """A liveliness token: watchers see it appear now and vanish on close or when this process dies."""

    @abc.abstractmethod
    def watch_tokens(self, key_expr: str, on_change: TokenChange) -> Handle:
        """Report tokens matching ``key_expr``: those already present, then every change."""

    @abc.abstractmethod
    def serve(self, key: str, answer: Answer) -> Handle:
        """Answer queries on ``key`` with ``answer()`` (None: no answer)."""

    @abc.abstractmethod
    def query(self, key: str, timeout: float) -> bytes | None:
        """Blocking: the payload of the first answer to a query on ``key``, or None. Not from asyncio code."""

    @abc.abstractmethod
    def fetch(self, key: str, deliver: Deliver, *, timeout: float = 1.0) -> None:
        """Non-blocking: ask ``key``'s server for its latest message; an answer arrives through ``deliver``
        as an Envelope, like a publication (a new subscriber's way to catch up)."""

    @abc.abstractmethod
    def close(self) -> None: ...


class AsyncInbox:
    """Hands items from any thread to the asyncio loop that created it, in arrival order.

    A burst costs one wake-up of the loop, not one per item: ``deliver`` appends under a lock and only
    the first item after the loop has looked schedules a wake-up (measured: the self-pipe write and the
    queue's futures were a third of a robot's runtime cost)."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.loop = loop or asyncio.get_running_loop()
        self._items: deque[object] = deque()
        self._lock = threading.Lock()
        self._wake_scheduled = False
        self._waiter: asyncio.Future | None = None
        self.closed = False

    def deliver(self, item: object) -> None:
        """From any thread."""
        if self.closed:
            return
        with self._lock:
            self._items.append(item)
            if self._wake_scheduled:
                return
            self._wake_scheduled = True
        try:
            self.loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop has closed: we are shutting down
            self.closed = True

    def _wake(self) -> None:
        with self._lock:
            self._wake_scheduled = False
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def _arrival(self) -> None:
        self._waiter = self.loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    async def get(self) -> object:
        """The next item, waiting for one if there is none."""
        while True:
            with self._lock:
                if self._items:
                    return self._items.popleft()
            await self._arrival()

    async def get_batch(self) -> list[object]:
        """Every item waiting now (at least one), oldest first."""
        while True:
            items = self.take_ready()
            if items:
                return items
            await self._arrival()

    def take_ready(self) -> list[object]:
        """Every item waiting now (possibly none), oldest first. Never blocks."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items


def wall_ns() -> int:
    return time.time_ns()


def fetch_when_served(transport: Transport, key: str, server_token: str, timeout: float) -> bytes | None:
    """Blocking: wait for the server's liveliness token, then query ``key``; None after ``timeout`` s.

    The server declares its queryable before its token, but a Zenoh client may learn of the token before
    the queryable's route reaches it, so the query is repeated until it is answered.
    """
    deadline = time.monotonic() + timeout
    seen = threading.Event()
    handle = transport.watch_tokens(server_token, lambda _key, up: seen.set() if up else None)
    try:
        if not seen.wait(timeout):
            return None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            answer = transport.query(key, timeout=min(0.5, remaining))
            if answer is not None:
                return answer
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))  # a retry, not a synchronisation
    finally:
        handle.close()


# ----------------------------------------------------------------------------- in memory


class _MemoryHandle(Handle):
    def __init__(self, remove: Callable[[], None]) -> None:
        self._remove: Callable[[], None] | None = remove

    def close(self) -> None:
        if self._remove is not None:
            self._remove()
            self._remove = None


@dataclass
class MemoryHub:
    """The shared medium of in-memory transports: delivers synchronously, in publication order."""

    subscriptions: list[tuple[str, Deliver]] = field(default_factory=list)
    tokens: dict[str, int] = field(default_factory=dict)
    watchers: list[tuple[str, TokenChange]] = field(default_factory=list)
    queryables: dict[str, Answer] = field(default_factory=dict)
    lock: threading.RLock = field(default_factory=threading.RLock)


class _MemoryBuffer(Buffer):
    def __init__(self) -> None:
        self.items: deque[Envelope] = deque()
        self.lock = threading.Lock()
        self.handle: Handle | None = None

    def put(self, env: Envelope) -> None:
        with self.lock:
            self.items.append(env)

    def drain(self) -> list[Envelope]:
        with self.lock:
            out = list(self.items)
            self.items.clear()
        return out

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None


class MemoryTransport(Transport):
    def __init__(self, hub: MemoryHub, *, clock_ns: Callable[[], int] = wall_ns) -> None:
        self.hub = hub
        self.clock_ns = clock_ns
        self._handles: list[Handle] = []
        self._closed = False

    def publish(self, key: str, payload: bytes, *, seq: int, stamp_ns: int) -> None:
        if self._closed:
            raise RuntimeError("publish on a closed transport")
        with self.hub.lock:
            targets = [d for expr, d in self.hub.subscriptions if key_matches(expr, key)]
        for deliver in targets:  # the medium stamps each message as it passes, as a Zenoh router does
            now = self.clock_ns()
            deliver(Envelope(key=key, payload=payload, seq=seq, stamp_ns=stamp_ns, received_ns=now, routed_ns=now))

    def _track(self, handle: Handle) -> Handle:
        self._handles.append(handle)
        return handle

    def subscribe(self, key_expr: str, deliver: Deliver) -> Handle:
        entry = (key_expr, deliver)
        with self.hub.lock:
            self.hub.subscriptions.append(entry)

        def remove() -> None:
            with self.hub.lock:
                if entry in self.hub.subscriptions:
                    self.hub.subscriptions.remove(entry)

        return self._track(_MemoryHandle(remove))

    def subscribe_buffered(self, key_expr: str, *, capacity: int = BUFFER_CAPACITY) -> Buffer:
        buffer = _MemoryBuffer()
        buffer.handle = self.subscribe(key_expr, buffer.put)
        return buffer

    def declare_token(self, key: str) -> Handle:
        with self.hub.lock:
            self.hub.tokens[key] = self.hub.tokens.get(key, 0) + 1
            watchers = [w for expr, w in self.hub.watchers if key_matches(expr, key)]
        for w in watchers:
            w(key, True)

        def remove() -> None:
            with self.hub.lock:
                self.hub.tokens[key] -= 1
                gone = self.hub.tokens[key] == 0
                if gone:
                    del self.hub.tokens[key]
                targets = [w for expr, w in self.hub.watchers if key_matches(expr, key)] if gone else []
            for w in targets:
                w(key, False)

        return self._track(_MemoryHandle(remove))

    def watch_tokens(self, key_expr: str, on_change: TokenChange) -> Handle:
        entry = (key_expr, on_change)
        with self.hub.lock:
            self.hub.watchers.append(entry)
            present = [k for k in self.hub.tokens if key_matches(key_expr, k)]
        for k in present:
            on_change(k, True)

        def remove() -> None:
            with self.hub.lock:
                if entry in self.hub.watchers:
                    self.hub.watchers.remove(entry)

        return self._track(_MemoryHandle(remove))

    def serve(self, key: str, answer: Answer) -> Handle:
        with self.hub.lock:
            self.hub.queryables[key] = answer

        def remove() -> None:
            with self.hub.lock:
                if self.hub.queryables.get(key) is answer:
                    del self.hub.queryables[key]

        return self._track(_MemoryHandle(remove))

    def _ask(self, key: str) -> Reply | None:
        with self.hub.lock:
            answer = self.hub.queryables.get(key)
        return None if answer is None else answer()

    def query(self, key: str, timeout: float) -> bytes | None:
        reply = self._ask(key)
        return None if reply is None else reply[0]

    def fetch(self, key: str, deliver: Deliver, *, timeout: float = 1.0) -> None:
        reply = self._ask(key)
        if reply is not None:
            payload, seq, stamp = reply
            deliver(Envelope(key=key, payload=payload, seq=seq, stamp_ns=stamp, received_ns=self.clock_ns()))

    def close(self) -> None:
        """Undeclares everything, as a dying process's session would."""
        self._closed = True
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()
