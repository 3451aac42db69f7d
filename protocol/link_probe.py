"""Why a router-to-router link did not come up: a probe of the peer's endpoint, in plain words.

Zenoh reports a refused link only as a timeout. The probe opens the same kind of connection itself (TCP,
then the TLS handshake with the router's own CA, certificate and key) and tells the cases apart:
nothing listening; the peer's certificate not trusted by our CA; our certificate refused by the peer
(mutual TLS); or a handshake that succeeds, so the Zenoh session itself was refused, which between two
rac routers means the user or password (``transport.auth.usrpwd``).
"""

from __future__ import annotations

import socket
import ssl
from typing import Any

PROBE_TIMEOUT_S = 2.0
ALERT_WAIT_S = 0.5  # a TLS 1.3 server refuses a client certificate after the handshake, with an alert


def diagnose_link(endpoint: str, *, tls: dict[str, Any] | None = None) -> str:
    """One sentence on what refused the link to ``endpoint`` (``tcp/A.B.C.D:PORT``, ``tls/...``)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls"):
        return f"{endpoint}: no probe for {proto} links; see the router log on both hosts"
    try:
        sock = socket.create_connection((host, int(port)), timeout=PROBE_TIMEOUT_S)
    except OSError as exc:
        return f"cannot reach {endpoint} ({exc.strerror or exc}): is a router listening there (--link-listen)?"
    with sock:
        if proto == "tcp":
            return (
                f"{endpoint} accepts connections but refused the Zenoh session: wrong user or password "
                f"(transport.auth.usrpwd), or it expects TLS"
            )
        return _probe_tls(sock, endpoint, host, tls or {})


def _context(tls: dict[str, Any]) -> ssl.SSLContext:
    ca = tls.get("root_ca_certificate")
    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=ca) if ca else ssl.create_default_context()
    ctx.check_hostname = tls.get("verify_name_on_connect") is not False
    cert, key = tls.get("connect_certificate"), tls.get("connect_private_key")
    if cert and key:
        ctx.load_cert_chain(cert, key)
    return ctx


def _probe_tls(sock: socket.socket, endpoint: str, host: str, tls: dict[str, Any]) -> str:
    try:
        ctx = _context(tls)
    except (OSError, ssl.SSLError) as exc:
        return f"cannot load this router's TLS files (transport.link.tls): {exc}"
    try:
        with ctx.wrap_socket(sock, server_hostname=host) as conn:
            conn.settimeout(ALERT_WAIT_S)
            try:
                conn.recv(1)
            except TimeoutError:
                pass  # no alert: the peer took our certificate and waits for Zenoh's handshake
    except ssl.SSLCertVerificationError as exc:
        return (
            f"the certificate of {endpoint} is not trusted ({exc.verify_message}): "
            f"transport.link.tls.root_ca_certificate must be the CA that signed it"
        )
    except ssl.SSLError as exc:
        return (
            f"{endpoint} refused this router's certificate ({exc.reason or exc}): "
            f"transport.link.tls.connect_certificate must be signed by a CA that router trusts"
        )
    except OSError as exc:
        return f"the TLS handshake with {endpoint} failed ({exc.strerror or exc})"
    return (
        f"{endpoint} accepted the TLS handshake and this router's certificate but refused the Zenoh "
        f"session: wrong user or password (transport.auth.usrpwd)"
    )
