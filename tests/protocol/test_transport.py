"""One conformance suite, run against every transport: in-memory and Zenoh (a real router on loopback)."""

from __future__ import annotations

import json
import threading
import time

import pytest
from procs import Spawned, router

from protocol.errors import ConfigError
from protocol.keys import Keys, key_matches
from protocol.transport import MemoryHub, MemoryTransport, pack_header, unpack_header
from protocol.zenoh_transport import ZenohTransport, check_endpoint, client_config, router_config


@pytest.fixture(scope="module")
def zenoh_endpoint(tmp_path_factory):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path_factory.mktemp("router")) as endpoint:
            yield endpoint
    finally:
        spawned.reap()


@pytest.fixture(params=["memory", pytest.param("zenoh", marks=pytest.mark.processes)])  # a router process
def pair(request):
    """Two transports on one medium."""
    if request.param == "memory":
        hub = MemoryHub()
        a, b = MemoryTransport(hub), MemoryTransport(hub)
    else:
        endpoint = request.getfixturevalue("zenoh_endpoint")
        a, b = ZenohTransport(endpoint), ZenohTransport(endpoint)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


class Collector:
    def __init__(self) -> None:
        self.items: list = []
        self.cond = threading.Condition()

    def __call__(self, item) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def wait(self, count: int, timeout: float = 10.0) -> list:
        deadline = time.monotonic() + timeout
        with self.cond:
            while len(self.items) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"got {len(self.items)} of {count}: {self.items}")
                self.cond.wait(remaining)
            return list(self.items)


def settle(a, b, key: str) -> None:
    """Wait until a subscription of b's is known to a: publish probes until one arrives."""
    seen = Collector()
    handle = b.subscribe(key + "/probe", seen)
    for k in range(200):
        a.publish(key + "/probe", b"{}", seq=k, stamp_ns=1)
        try:
            seen.wait(1, timeout=0.05)
            break
        except TimeoutError:
            continue
    handle.close()


def test_publish_subscribe_with_wildcards_and_headers(pair):
    a, b = pair
    got = Collector()
    handle = b.subscribe("rac/r1/robot/*/state", got)
    settle(a, b, "rac/r1/robot/x")
    a.publish("rac/r1/robot/3/state", b'{"a": 1}', seq=7, stamp_ns=123)
    a.publish("rac/r1/robot/3/cmd", b"{}", seq=0, stamp_ns=1)  # not matched
    a.publish("rac/r2/robot/3/state", b"{}", seq=0, stamp_ns=1)  # another run
    env = got.wait(1)[0]
    assert (env.key, env.payload, env.seq, env.stamp_ns) == ("rac/r1/robot/3/state", b'{"a": 1}', 7, 123)
    assert env.received_ns > 1_700_000_000_000_000_000
    handle.close()


def test_arrival_order_holds_across_delivered_and_buffered_messages(pair):
    """A buffered message drained late still sorts before one that was delivered after it (on Zenoh both
    carry the router's timestamp), so a process that falls behind its inbox knows what came first."""
    a, b = pair
    got = Collector()
    handle = b.subscribe("rac/r1/obs", got)
    buffer = b.subscribe_buffered("rac/r1/flood")
    settle(a, b, "rac/r1")
    for k in range(200):  # until the buffered subscription is known too
        a.publish("rac/r1/flood", b"probe", seq=k, stamp_ns=1)
        time.sleep(0.01)
        if buffer.drain():
            break
    a.publish("rac/r1/obs", b"1", seq=0, stamp_ns=1)
    a.publish("rac/r1/flood", b"2", seq=0, stamp_ns=1)
    time.sleep(0.05)
    a.publish("rac/r1/obs", b"3", seq=1, stamp_ns=1)
    first, third = got.wait(2)
    time.sleep(0.05)
    (second,) = [e for e in buffer.drain() if e.payload != b"probe"]  # a probe may still have been on its way
    assert [e.payload for e in (first, second, third)] == [b"1", b"2", b"3"]
    assert all(e.routed_ns is not None for e in (first, second, third))  # the router (or the medium) stamped it
    assert first.arrived_ns <= second.arrived_ns < third.arrived_ns
    handle.close()
    buffer.close()


def test_tokens_are_reported_with_history_and_when_they_go(pair):
    a, b = pair
    token = a.declare_token("rac/r1/alive/robot/0")
    changes = Collector()
    watch = b.watch_tokens("rac/r1/alive/**", lambda k, up: changes((k, up)))
    assert changes.wait(1)[0] == ("rac/r1/alive/robot/0", True)
    token.close()
    assert changes.wait(2)[1] == ("rac/r1/alive/robot/0", False)
    watch.close()


def test_serve_query_and_fetch(pair):
    a, b = pair
    handle = a.serve("rac/r1/scenario", lambda: (b"hello", 4, 99))
    token = a.declare_token("rac/r1/alive/world")  # kept: a dropped Zenoh token is undeclared
    from protocol.transport import fetch_when_served

    assert fetch_when_served(b, "rac/r1/scenario", "rac/r1/alive/world", 10.0) == b"hello"
    got = Collector()
    b.fetch("rac/r1/scenario", got, timeout=10.0)  # the answer comes at once; a loaded host may take longer
    env = got.wait(1)[0]
    assert (env.payload, env.seq, env.stamp_ns) == (b"hello", 4, 99)
    handle.close()
    token.close()


def test_closing_undeclares_everything(pair):
    a, b = pair
    got = Collector()
    handle = b.subscribe("rac/r1/x", got)
    settle(a, b, "rac/r1")
    handle.close()
    handle.close()  # idempotent
    a.publish("rac/r1/x", b"{}", seq=0, stamp_ns=1)
    with pytest.raises(TimeoutError):
        got.wait(1, timeout=0.3)


def test_header_codec_rejects_malformed_headers():
    assert unpack_header(pack_header(5, 6)) == (5, 6)
    assert unpack_header(None) == (None, None)
    assert unpack_header(b"short") == (None, None)


def test_key_matching_follows_zenoh_wildcards():
    assert key_matches("rac/a/**", "rac/a/robot/1/state")
    assert key_matches("rac/a/robot/*/state", "rac/a/robot/1/state")
    assert not key_matches("rac/a/robot/*/state", "rac/a/robot/1/2/state")
    assert not key_matches("rac/a/**", "rac/b/x")
    keys = Keys("run-1")
    assert keys.parse_robot("rac/run-1/robot/12/flood") == (12, "flood")
    assert keys.parse_robot("rac/run-1/robot/x/flood") is None
    assert keys.parse_robot("rac/run-2/robot/1/flood") is None
    with pytest.raises(ValueError, match="run id"):
        Keys("a/b")


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:0", "tcp/127.0.0.1:65536", "tcp/127.0.0.1:99999"])
def test_a_loopback_endpoint_needs_a_port_in_range(endpoint):
    with pytest.raises(ConfigError, match="a port in 1-65535"):
        check_endpoint(endpoint)
    assert check_endpoint("tcp/127.0.0.1:65535") == "tcp/127.0.0.1:65535"


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/0.0.0.0:7447", "tcp/192.168.1.2:7447", "tcp/[::]:7447", "tcp/localhost:7447", "udp/10.0.0.1:1", ""],
)
def test_only_loopback_endpoints_are_accepted(endpoint):
    with pytest.raises(ConfigError, match="loopback only"):
        check_endpoint(endpoint)
    with pytest.raises(ConfigError):
        client_config(endpoint)
    with pytest.raises(ConfigError):
        router_config(endpoint)


def test_configs_disable_scouting_and_never_listen_by_default():
    conf = client_config("tcp/127.0.0.1:7447")
    get = lambda c, key: json.loads(c.get_json(key))  # noqa: E731
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is False
    assert get(conf, "listen/endpoints") == []
    r = router_config("unixsock-stream//tmp/rac.sock")
    assert get(r, "listen/endpoints") == ["unixsock-stream//tmp/rac.sock"]
    assert get(r, "scouting/multicast/enabled") is False
    assert get(r, "timestamping/enabled") in (True, {"router": True, "peer": True, "client": True})  # arrival order
    with pytest.raises(ConfigError, match="rac sets it"):
        router_config("tcp/127.0.0.1:7447", extra={"listen": {"endpoints": ["tcp/0.0.0.0:1"]}})


@pytest.mark.processes
def test_a_router_a_moment_late_is_waited_for():
    """The client retries for CLIENT_CONNECT_S (Zenoh's client default is one attempt): a router that comes
    up half a second after the client started is reached."""
    import zenoh

    from protocol.zenoh_transport import CLIENT_CONNECT_S, free_loopback_endpoint

    endpoint = free_loopback_endpoint()
    late: list = []
    starter = threading.Timer(0.5, lambda: late.append(zenoh.open(router_config(endpoint))))
    started = time.monotonic()
    starter.start()
    try:
        client = ZenohTransport(endpoint)
        took = time.monotonic() - started
        client.close()
    finally:
        starter.join()
        for session in late:
            session.close()
    assert 0.5 <= took < CLIENT_CONNECT_S, took


@pytest.mark.processes
def test_no_router_is_a_clear_error_not_a_traceback():
    import subprocess
    import sys

    from protocol.errors import RuntimeFailure
    from protocol.zenoh_transport import free_loopback_endpoint

    nowhere = free_loopback_endpoint()
    with pytest.raises(RuntimeFailure, match=f"cannot reach a Zenoh router at {nowhere} within 3 s"):
        ZenohTransport(nowhere)
    proc = subprocess.run(
        [sys.executable, "-m", "agents", "--connect", nowhere, "--run-id", "x", "--robot", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "cannot reach a Zenoh router" in proc.stderr and "Traceback" not in proc.stderr


def test_extra_client_configuration_merges_but_cannot_move_endpoints(tmp_path, monkeypatch):
    from protocol.zenoh_transport import client_extra

    extra = tmp_path / "client.json"
    extra.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "lab", "password": "secret"}}}}))
    monkeypatch.setenv("RAC_ZENOH_CLIENT_EXTRA", str(extra))
    conf = client_config("tcp/127.0.0.1:7447", extra=client_extra())
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "lab"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000  # rac's lease is kept
    with pytest.raises(ConfigError, match="client config connect: expected not set in the extra config"):
        client_config("tcp/127.0.0.1:7447", extra={"connect": {"endpoints": ["tcp/10.0.0.1:7447"]}})
    extra.write_text("{not json")
    with pytest.raises(ConfigError, match="expected a readable JSON router configuration"):
        client_extra()
