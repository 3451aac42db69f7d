"""Router-to-router links: an explicit opt-in on named addresses, and the reasons a link is refused.

The refusals are exercised on loopback addresses (127.0.0.2 and up are loopback too) with real Zenoh
routers in this process: a certificate from another CA either way, a wrong password, nothing listening.
The same on real network stacks is tests/world/nodes/test_multihost.py.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest
from certs import Authority, tls_extra

from protocol.errors import ConfigError, RuntimeFailure
from protocol.zenoh_transport import check_endpoint, check_link_endpoint, open_router, router_config_dict


@pytest.mark.parametrize(
    "endpoint",
    ["tls/10.0.0.1:7448", "tcp/192.168.3.4:1", "udp/10.1.2.3:65535", "quic/172.16.0.9:7448", "tls/127.0.0.2:7448"],
)
def test_named_unicast_addresses_are_accepted_as_router_links(endpoint):
    assert check_link_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/0.0.0.0:7448",
        "tls/224.0.0.1:7448",
        "udp/255.255.255.255:7448",
        "tcp/[::]:7448",
        "tls/lab-host:7448",
        "tls/10.0.0.1",
        "tls/10.0.0.1:0",
        "tls/10.0.0.1:70000",
        "tls/10.0.0.300:7448",
        "ws/10.0.0.1:7448",
        "",
        7448,
    ],
)
def test_unspecified_multicast_broadcast_and_named_hosts_are_refused(endpoint):
    with pytest.raises(ConfigError, match="named IPv4 address"):
        check_link_endpoint(endpoint)


def test_links_are_added_only_when_given_and_scouting_stays_off():
    plain = router_config_dict("tcp/127.0.0.1:7447")
    assert plain["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"] and plain["connect"]["endpoints"] == []
    linked = router_config_dict(
        "tcp/127.0.0.1:7447", link_listen=("tls/10.0.0.1:7448",), link_connect=("tls/10.0.0.2:7448",), link_timeout_s=5
    )
    assert linked["listen"]["endpoints"] == ["tcp/127.0.0.1:7447", "tls/10.0.0.1:7448"]
    assert linked["connect"]["endpoints"] == ["tls/10.0.0.2:7448"]
    assert linked["connect"]["exit_on_failure"] is True and linked["connect"]["timeout_ms"] == 5000
    for conf in (plain, linked):
        assert conf["scouting"]["multicast"]["enabled"] is False and conf["scouting"]["gossip"]["enabled"] is False
    with pytest.raises(ConfigError, match="router --link-listen"):
        router_config_dict("tcp/127.0.0.1:7447", link_listen=("tcp/0.0.0.0:7448",))
    with pytest.raises(ConfigError, match="router --link-timeout"):
        router_config_dict("tcp/127.0.0.1:7447", link_connect=("tcp/10.0.0.2:7448",), link_timeout_s=0)
    with pytest.raises(ConfigError, match="loopback only"):  # clients and the router's own listener stay local
        check_endpoint("tcp/10.0.0.1:7447")


def test_extra_tls_keeps_rac_lease():
    conf = router_config_dict("tcp/127.0.0.1:7447", extra={"transport": {"link": {"tls": {"enable_mtls": True}}}})
    assert conf["transport"]["link"]["tls"] == {"enable_mtls": True}
    assert conf["transport"]["link"]["tx"]["lease"] == 1000


def test_the_router_command_refuses_a_wildcard_link():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "world.nodes.router",
            "--listen",
            "tcp/127.0.0.1:7447",
            "--link-listen",
            "tls/0.0.0.0:7448",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "rac router: error: router --link-listen: expected tcp|tls|udp|quic/A.B.C.D:PORT" in proc.stderr


# ----------------------------------------------------------------------------- refusals, on loopback


def _free(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pki")
    lab, other = Authority(folder, "lab"), Authority(folder, "other")
    users = folder / "users.txt"
    users.write_text("rac:s3cret\n")
    return folder, lab, other, users


@pytest.fixture(scope="module")
def hub(pki):
    _, lab, _, users = pki
    cert, key = lab.issue("hub", ["127.0.0.2"])
    link = f"tls/127.0.0.2:{_free('127.0.0.2')}"
    local = f"tcp/127.0.0.1:{_free('127.0.0.1')}"
    session = open_router(
        local, link_listen=(link,), extra=tls_extra(lab.path, cert, key, user="rac", password="s3cret", users=users)
    )
    yield local, link
    session.close()


def _spoke(
    pki,
    link: str,
    *,
    ca: Authority | None = None,
    signer: Authority | None = None,
    password: str = "s3cret",
    link_timeout_s: float = 1.0,  # what a refusal waits; a link that comes up returns at once
):
    _, lab, _, users = pki
    cert, key = (signer or lab).issue("spoke", ["127.0.0.3"])
    extra = tls_extra((ca or lab).path, cert, key, user="rac", password=password, users=users)
    listen = f"tcp/127.0.0.1:{_free('127.0.0.1')}"
    return open_router(listen, link_connect=(link,), link_timeout_s=link_timeout_s, extra=extra)


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_a_router_with_the_right_certificate_and_password_links(pki, hub):
    _, link = hub
    spoke = _spoke(pki, link, link_timeout_s=20.0)  # a TLS handshake on a loaded host may take over 1 s
    try:
        assert len(spoke.info.routers_zid()) == 1
    finally:
        spoke.close()


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_a_certificate_from_another_ca_is_refused_with_the_reason(pki, hub):
    _, link = hub
    with pytest.raises(RuntimeFailure, match="refused this router's certificate") as found:
        _spoke(pki, link, signer=pki[2])
    assert f"no link to the router at {link} within 1 s" in str(found.value)
    assert "transport.link.tls.connect_certificate must be signed by a CA that router trusts" in str(found.value)


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_a_peer_certificate_our_ca_did_not_sign_is_refused_with_the_reason(pki, hub):
    _, link = hub
    with pytest.raises(RuntimeFailure, match=f"the certificate of {link} is not trusted"):
        _spoke(pki, link, ca=pki[2])


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_a_wrong_password_is_refused_with_the_reason(pki, hub):
    _, link = hub
    with pytest.raises(RuntimeFailure, match="refused the Zenoh session: wrong user or password"):
        _spoke(pki, link, password="guess")


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_nothing_listening_is_said_so(pki):
    link = f"tls/127.0.0.2:{_free('127.0.0.2')}"
    with pytest.raises(RuntimeFailure, match="cannot reach .*is a router listening there"):
        _spoke(pki, link)


@pytest.mark.processes  # Zenoh routers with TLS links, in this process
def test_clients_of_a_router_with_a_password_need_it_too(pki, hub, tmp_path, monkeypatch):
    from protocol.zenoh_transport import ZenohTransport

    local, _ = hub
    with pytest.raises(RuntimeFailure, match="cannot reach a Zenoh router"):
        ZenohTransport(local)
    creds = tmp_path / "client.json"
    creds.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "rac", "password": "s3cret"}}}}))
    monkeypatch.setenv("RAC_ZENOH_CLIENT_EXTRA", str(creds))
    ZenohTransport(local).close()
