"""The Zenoh transport, and the only place Zenoh configurations are made.

Loopback by default, always: every configuration disables multicast and gossip scouting and listens or
connects only on 127.0.0.1 or a unix socket; anything else is refused. The topology is one router-mode
process per host with every robot, the world and the recorder as its clients (measured: a full peer mesh
loses messages at 50 robots).

The one exception is an explicit opt-in of a router: links to other hosts' routers (``link_listen``,
``link_connect``, given on ``rac router``'s command line), each on a named IPv4 address and port, never
0.0.0.0, a multicast or a broadcast address; scouting stays off, so a router talks to exactly the routers
it was told about. Clients never leave loopback.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import os
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from protocol.errors import ConfigError, RuntimeFailure
from protocol.lifecycle import session_lease
from protocol.link_probe import diagnose_link
from protocol.transport import (
    BUFFER_CAPACITY,
    Answer,
    Buffer,
    Deliver,
    Envelope,
    Handle,
    TokenChange,
    Transport,
    pack_header,
    unpack_header,
    wall_ns,
)

log = logging.getLogger(__name__)

_LOOPBACK = re.compile(r"^(?:tcp|tls|quic|udp)/127\.0\.0\.1:(\d{1,5})$|^unixsock-stream/\S+$")


def check_endpoint(endpoint: str, *, what: str = "endpoint") -> str:
    m = _LOOPBACK.match(endpoint)
    if not m:
        raise ConfigError(what, "tcp/127.0.0.1:PORT or unixsock-stream/PATH (loopback only)", endpoint)
    if m.group(1) is not None and not 1 <= int(m.group(1)) <= 65535:
        raise ConfigError(what, "tcp/127.0.0.1:PORT with a port in 1-65535", endpoint)
    return endpoint


_LINK = re.compile(r"^(tcp|tls|udp|quic)/([0-9]{1,3}(?:\.[0-9]{1,3}){3}):([0-9]{1,5})$")
LINK_FORM = "tcp|tls|udp|quic/A.B.C.D:PORT on a named IPv4 address (never 0.0.0.0, multicast or broadcast)"


def check_link_endpoint(endpoint: str, *, what: str = "router link") -> str:
    """A router-to-router endpoint: a protocol, a named unicast IPv4 address and a port in 1-65535.
    Host names are refused too (no name resolution decides where a router listens)."""
    m = _LINK.match(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ConfigError(what, LINK_FORM, endpoint)
    try:
        address = ipaddress.IPv4Address(m.group(2))
    except ipaddress.AddressValueError:
        raise ConfigError(what, LINK_FORM, endpoint) from None
    if address.is_unspecified or address.is_multicast or address == ipaddress.IPv4Address("255.255.255.255"):
        raise ConfigError(what, LINK_FORM, endpoint)
    if not 1 <= int(m.group(3)) <= 65535:
        raise ConfigError(what, f"{LINK_FORM}, a port in 1-65535", endpoint)
    return endpoint


def free_loopback_endpoint() -> str:
    """A currently free TCP port on 127.0.0.1 (the OS picks it, so parallel test runs do not collide)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _base(mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0},
        "adminspace": {"enabled": False},
        "transport": {"link": {"tx": {"lease": round(session_lease() * 1000)}}},
    }


def router_config_dict(
    listen: str,
    *,
    link_listen: tuple[str, ...] = (),
    link_connect: tuple[str, ...] = (),
    link_timeout_s: float = 30.0,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A router's configuration as a dict: it listens on one loopback endpoint for its clients and, only
    when asked, on ``link_listen`` for other hosts' routers and connects to ``link_connect`` (opening the
    session then fails unless those links come up within ``link_timeout_s``). ``extra`` adds sections
    such as TLS, user/password authentication or access_control (see docs/deployment.md)."""
    conf = _base("router")
    links = [check_link_endpoint(e, what="router --link-listen") for e in link_listen]
    conf["listen"] = {"endpoints": [check_endpoint(listen, what="router listen"), *links]}
    conf["connect"] = {"endpoints": [check_link_endpoint(e, what="router --link-connect") for e in link_connect]}
    if link_connect:
        if not link_timeout_s > 0:
            raise ConfigError("router --link-timeout", "a positive number of seconds", link_timeout_s)
        conf["connect"].update(
            {
                "exit_on_failure": True,
                "timeout_ms": round(link_timeout_s * 1000),
                "retry": {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2},
            }
        )
    # it stamps every publication it forwards: the one order of arrival the robots' steps keep (Zenoh's
    # default for a router, pinned here)
    conf["timestamping"] = {"enabled": True}
    _merge_extra(conf, extra, "router config")
    return conf


def router_config(
    listen: str,
    *,
    link_listen: tuple[str, ...] = (),
    link_connect: tuple[str, ...] = (),
    link_timeout_s: float = 30.0,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """``router_config_dict`` as a Zenoh configuration."""
    conf = router_config_dict(
        listen, link_listen=link_listen, link_connect=link_connect, link_timeout_s=link_timeout_s, extra=extra
    )
    return zenoh.Config.from_json5(json.dumps(conf))


CLIENT_CONNECT_S = 3.0  # how long a client keeps trying to reach its router before it fails


def client_config(connect: str, *, extra: dict[str, Any] | None = None) -> zenoh.Config:
    """A client of one loopback router. ``extra`` adds sections such as TLS root certificates or user
    credentials (``$RAC_ZENOH_CLIENT_EXTRA``, see the README); it may not set listen, connect, mode or scouting.

    It tries for ``CLIENT_CONNECT_S``, every 0.1 s at first, where Zenoh's client default is one attempt: a
    router that is a moment late (a loaded machine, a router started by hand just after) is then waited for,
    and a missing one is still an error within seconds."""
    conf = _base("client")
    conf["connect"] = {
        "endpoints": [check_endpoint(connect, what="connect")],
        "timeout_ms": round(CLIENT_CONNECT_S * 1000),
        "exit_on_failure": True,
        "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
    }
    conf["listen"] = {"endpoints": []}  # never the default, which binds every interface
    _merge_extra(conf, extra, "client config")
    return zenoh.Config.from_json5(json.dumps(conf))


def client_extra() -> dict[str, Any] | None:
    """Extra client configuration from the JSON file named by $RAC_ZENOH_CLIENT_EXTRA, if set."""
    path = os.environ.get("RAC_ZENOH_CLIENT_EXTRA")
    return load_extra_config(path) if path else None


def _merge_extra(conf: dict[str, Any], extra: dict[str, Any] | None, what: str) -> None:
    if not extra:
        return
    for key in ("listen", "connect", "mode", "scouting"):
        if key in extra:
            raise ConfigError(f"{what} {key}", "not set in the extra config (rac sets it)", extra[key])
    for key, value in extra.items():
        if key == "transport" and isinstance(value, dict):  # keep rac's lease beside the user's TLS or auth
            _deep_merge(conf.setdefault("transport", {}), value)
        else:
            conf[key] = value


def _deep_merge(into: dict[str, Any], extra: dict[str, Any]) -> None:
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _deep_merge(into[key], value)
        else:
            into[key] = value


def load_extra_config(path: str | Path) -> dict[str, Any]:
    """Extra router or client configuration (TLS, credentials, access control) from a JSON file."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(str(path), "a readable JSON router configuration", str(exc)) from None
    if not isinstance(data, dict):
        raise ConfigError(str(path), "a JSON object", type(data).__name__)
    return data


_log_ready = False


def init_logging() -> None:
    global _log_ready
    if not _log_ready:
        zenoh.init_log_from_env_or("error")
        _log_ready = True


class _ZenohHandle(Handle):
    def __init__(self, entity: Any, on_close: Callable[[], None] | None = None) -> None:
        self._entity = entity
        self._on_close = on_close

    def close(self) -> None:
        if self._entity is not None:
            try:
                self._entity.undeclare()
            except zenoh.ZError as exc:  # the session may already be closed
                log.debug("undeclare: %s", exc)
            self._entity = None
            if self._on_close:
                self._on_close()


LINGER_S = 0.2
"""A closing session waits this long after its last publication, times the session lease in seconds (the
lease grows with the team: 0.2 s to 25 robots, 0.8 s at 100). At 100 robots stopping at once on 2 cores,
0.2 s lost 11 of the 100 robots' last event."""
ARRIVAL_WINDOW_NS = 2_000_000_000
"""How far before its receipt (for a buffered message, the drain) a message's router stamp may lie; a stamp
outside [receipt - this, receipt] (a forged or foreign-clock timestamp) is clamped into it."""


def _envelope(sample: zenoh.Sample, received_ns: int, routed_ns: int | None) -> Envelope:
    attachment = sample.attachment
    seq, stamp = unpack_header(attachment.to_bytes() if attachment is not None else None)
    return Envelope(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        seq=seq,
        stamp_ns=stamp,
        received_ns=received_ns,
        routed_ns=routed_ns,
    )


def router_stamp_ns(sample: zenoh.Sample, received_ns: int) -> int | None:
    """The router's timestamp of a sample (Unix ns), clamped to the window before its receipt; None if it
    carries none."""
    ts = sample.timestamp
    if ts is None:
        return None
    return min(received_ns, max(received_ns - ARRIVAL_WINDOW_NS, ts.get_time_as_ntp64().as_nanos()))


class _ZenohBuffer(Buffer):
    def __init__(self, subscriber: Any) -> None:
        self._subscriber = subscriber

    def drain(self) -> list[Envelope]:
        sub = self._subscriber
        if sub is None:
            return []
        out = []
        now = wall_ns()
        put = zenoh.SampleKind.PUT
        while (sample := sub.try_recv()) is not None:
            if sample.kind == put:
                routed = router_stamp_ns(sample, now)
                out.append(_envelope(sample, now if routed is None else routed, routed))
        return out

    def close(self) -> None:
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except zenoh.ZError as exc:  # the session may already be closed
                log.debug("undeclare: %s", exc)
            self._subscriber = None


class ZenohTransport(Transport):
    """A client session. Close it in ``finally``: an unclosed session can hang interpreter exit.

    Publications block rather than drop under congestion (Zenoh's default drops silently when the box is
    saturated): a slow recorder then slows the run instead of losing traffic; ticks the world could not keep
    are counted."""

    def __init__(self, connect: str, *, congestion_block: bool = True) -> None:
        init_logging()
        try:
            self.session = zenoh.open(client_config(connect, extra=client_extra()))
        except zenoh.ZError as exc:
            raise RuntimeFailure(
                f"cannot reach a Zenoh router at {connect} within {CLIENT_CONNECT_S:g} s ({exc})"
            ) from None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._congestion = zenoh.CongestionControl.BLOCK if congestion_block else zenoh.CongestionControl.DROP
        self._closed = False
        self._last_publish = -math.inf

    def advertise(self, key: str) -> None:
        if key not in self._publishers:
            self._publishers[key] = self.session.declare_publisher(key, congestion_control=self._congestion)

    def publish(self, key: str, payload: bytes, *, seq: int, stamp_ns: int) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            self.advertise(key)
            pub = self._publishers[key]
        pub.put(payload, attachment=pack_header(seq, stamp_ns))
        self._last_publish = time.monotonic()

    def subscribe(self, key_expr: str, deliver: Deliver) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                now = wall_ns()
                deliver(_envelope(sample, now, router_stamp_ns(sample, now)))

        sub = self.session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample, indirect=False))
        return _ZenohHandle(sub)

    def subscribe_buffered(self, key_expr: str, *, capacity: int = BUFFER_CAPACITY) -> Buffer:
        return _ZenohBuffer(self.session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity)))

    def declare_token(self, key: str) -> Handle:
        return _ZenohHandle(self.session.liveliness().declare_token(key))

    def watch_tokens(self, key_expr: str, on_change: TokenChange) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=False), history=True
        )
        return _ZenohHandle(sub)

    def serve(self, key: str, answer: Answer) -> Handle:
        def on_query(query: zenoh.Query) -> None:
            reply = answer()
            if reply is not None:
                payload, seq, stamp = reply
                query.reply(key, payload, attachment=pack_header(seq, stamp))

        return _ZenohHandle(self.session.declare_queryable(key, zenoh.handlers.Callback(on_query, indirect=False)))

    def query(self, key: str, timeout: float) -> bytes | None:
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def fetch(self, key: str, deliver: Deliver, *, timeout: float = 1.0) -> None:
        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                deliver(_envelope(reply.ok, wall_ns(), None))  # an answer, not a forwarded publication

        self.session.get(key, zenoh.handlers.Callback(on_reply, indirect=False), timeout=timeout)

    def close(self) -> None:
        """Undeclare everything and close the session, first lingering after the last
        publication: a session closed at once can drop what it has not sent yet (a robot's last event)."""
        if self._closed:
            return
        self._closed = True
        linger = LINGER_S * session_lease()
        since = time.monotonic() - self._last_publish
        if since < linger:
            time.sleep(linger - since)
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()
        self.session.close()


def open_router(
    listen: str,
    *,
    link_listen: tuple[str, ...] = (),
    link_connect: tuple[str, ...] = (),
    link_timeout_s: float = 30.0,
    extra: dict[str, Any] | None = None,
) -> zenoh.Session:
    """A router session. When a link to another router does not come up, the error says why, as far as
    a probe of that endpoint can tell (nothing listening, a certificate refused either way, or the
    session refused after the handshake: the user or password)."""

    init_logging()
    conf = router_config_dict(
        listen, link_listen=link_listen, link_connect=link_connect, link_timeout_s=link_timeout_s, extra=extra
    )
    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError as exc:
        if not link_connect:
            raise RuntimeFailure(f"cannot listen on {', '.join(conf['listen']['endpoints'])} ({exc})") from None
        tls = conf.get("transport", {}).get("link", {}).get("tls", {})
        why = "; ".join(diagnose_link(e, tls=tls) for e in link_connect)
        raise RuntimeFailure(
            f"no link to the router at {', '.join(link_connect)} within {link_timeout_s:g} s: {why}"
        ) from None
