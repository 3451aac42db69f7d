"""``rac run --live``: a real WebSocket client speaking the Foxglove protocol (subprotocol
``foxglove.sdk.v1``: JSON ``serverInfo`` and ``advertise``, a ``subscribe``, binary ``messageData``) watches
a run while it goes on. It decodes scene and truth messages with the project's own strict decoders, finds
the channels' schemas equal to the MCAP's, and a client joining late gets the latest scene at once. The
shipped layout's topics exist both live and in the file."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import struct
import time
from pathlib import Path

import pytest
from conftest import REAL_RUN
from foxglove_reader import datatypes
from mcap.reader import make_reader
from procs import Spawned
from websockets.exceptions import ConnectionClosed

from protocol import foxglove
from protocol.keys import topic_of
from protocol.recording import topic_schema
from protocol.records import TruthMsg
from protocol.wire import Limits, decode
from world.experiments.multihost import wait_for_output

pytestmark = pytest.mark.realtime

LAYOUT = Path(__file__).resolve().parents[3] / "world" / "foxglove" / "layout.json"
LIMITS = Limits(n=4, m=36)
SUBPROTOCOL = "foxglove.sdk.v1"
ADVERTISE_LAG_NS = 1_000_000_000  # a topic's first message reaches the live client within this (wall)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol, just enough to subscribe and read messages."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.subscriptions: dict[int, str] = {}  # subscription id -> topic
        self.server_info: dict | None = None

    async def until_advertised(self, topics: set[str], timeout: float) -> None:
        async with asyncio.timeout(timeout):
            while not topics <= set(self.channels):
                await self._control(await self.ws.recv())

    async def _control(self, frame) -> tuple[str, int, bytes] | None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in msg["channels"]})
            return None
        opcode, sub, log_time = struct.unpack_from("<BIQ", frame)
        assert opcode == 1  # messageData
        return self.subscriptions[sub], log_time, bytes(frame[13:])

    async def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sub = len(self.subscriptions) + 1
            self.subscriptions[sub] = topic
            subs.append({"id": sub, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def until_closed(self, timeout: float) -> None:
        async with asyncio.timeout(timeout):
            try:
                while True:
                    await self._control(await self.ws.recv())
            except ConnectionClosed:
                return

    async def next_message(self, timeout: float) -> tuple[str, int, bytes]:
        async with asyncio.timeout(timeout):
            while True:
                got = await self._control(await self.ws.recv())
                if got is not None:
                    return got


async def _watch(port: int, stop_run) -> dict:
    from websockets.asyncio.client import connect

    url = f"ws://127.0.0.1:{port}"
    wanted = {"/viz/scene", "/world/truth"}
    async with connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        first = FoxgloveClient(ws)
        await first.until_advertised(wanted, timeout=60)
        await first.subscribe(sorted(wanted))
        decoded: dict[str, object] = {}
        while set(decoded) != wanted:
            topic, _, payload = await first.next_message(timeout=30)
            kind = foxglove.SceneUpdate if topic == "/viz/scene" else TruthMsg
            decoded[topic] = decode(kind, payload, LIMITS)
        async with connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws2:
            late = FoxgloveClient(ws2)
            await late.until_advertised({"/viz/scene"}, timeout=10)
            subscribed_ns = time.time_ns()
            await late.subscribe(["/viz/scene"])
            topic, log_time, payload = await late.next_message(timeout=30)
            late_scene = decode(foxglove.SceneUpdate, payload, LIMITS)
        await first.until_advertised({"/viz/phi", "/viz/phi_hat"}, timeout=30)
        stop_run()
        await first.until_closed(timeout=60)  # every channel the run advertised, to the run's end
        return {
            "watched_until_ns": time.time_ns(),
            "channels": first.channels,
            "server": first.server_info,
            "decoded": decoded,
            "late": (topic, log_time, subscribed_ns, late_scene),
        }


def test_a_foxglove_client_watches_the_run_live_and_a_late_one_gets_the_latest_scene(tmp_path):
    port = _free_port()
    spawned = Spawned()
    args = ["-m", "world.cli", "run", "--logs", str(tmp_path), "--run-id", "live", "--live", str(port)]
    # a run that cannot end while it is watched (one that converged in 15 s of a loaded CI host's wall time
    # closed the connection under the client): the test ends it, and a stopped run's log is intact
    for override in [*REAL_RUN, "network.viz_interval=2.0", "run.duration=600", "run.stop_on_convergence=false"]:
        args += ["-s", override]
    try:
        launcher = spawned.start(args, log=tmp_path / "launcher.log")
        wait_for_output(launcher, tmp_path / "live.d" / "live.log", "live view on ws://", timeout=60)

        def stop_run() -> None:
            assert launcher.poll() is None, _tail(tmp_path)
            launcher.send_signal(signal.SIGINT)

        try:
            seen = asyncio.run(_watch(port, stop_run))
        except (ConnectionClosed, TimeoutError) as exc:
            pytest.fail(f"the live view: {type(exc).__name__} {exc}\n{_tail(tmp_path)}")
        assert launcher.wait(timeout=120) == 130, _tail(tmp_path)
    finally:
        spawned.reap()
    assert seen["server"]["name"] == "rac live"
    scene, truth = seen["decoded"]["/viz/scene"], seen["decoded"]["/world/truth"]
    assert isinstance(scene, foxglove.SceneUpdate) and len(scene.entities) > 0
    assert isinstance(truth, TruthMsg) and truth.cost > 0
    topic, log_time, subscribed_ns, _ = seen["late"]
    # a scene from before it joined: the latest, replayed to it (a client is sent only what comes after)
    assert topic == "/viz/scene" and log_time < subscribed_ns
    # the same channels and schemas as the log
    with (tmp_path / "live.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    in_log = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    for name in ("/viz/scene", "/world/truth"):
        channel = seen["channels"][name]
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        assert (channel["schemaName"], channel["schema"].encode()) == (in_log[name].name, in_log[name].data)
    assert topic_schema(TruthMsg)[0] == in_log["/world/truth"].name == "rac.Truth"
    for channel in seen["channels"].values():  # every channel advertised is one the apps read
        datatypes(json.loads(channel["schema"]), channel["schemaName"])
    # the shipped layout's topics, live and in the file
    layout_topics = {t.split(".")[0] for t in _layout_topics(json.loads(LAYOUT.read_text()))} - {"/clicked_point"}
    assert {"/viz/scene", "/viz/phi_hat", "/world/truth", "/world/log"} <= layout_topics
    assert all(topic_of(t) is not None for t in layout_topics)  # every one a topic of a run
    shown = {"/viz/scene", "/viz/phi", "/viz/phi_hat", "/world/truth"}  # /world/log only has warnings, if any
    assert shown <= layout_topics & set(in_log) & set(seen["channels"])
    # every other topic of the layout that had a message while the client watched (/world/log only has
    # warnings, which a loaded machine may give at any time) was advertised to it
    first_seen = first_log_times(tmp_path / "live.mcap", layout_topics & set(in_log))
    before = seen["watched_until_ns"] - ADVERTISE_LAG_NS
    assert {t for t, ns in first_seen.items() if ns < before} <= set(seen["channels"])
    out = (tmp_path / "live.d" / "live.log").read_text()
    assert "messages forwarded" in out and "0 rejected" in out


def _tail(tmp_path: Path) -> str:
    return "\n".join(
        f"{name}: ...{path.read_text()[-2000:]}"
        for name, path in (("live", tmp_path / "live.d" / "live.log"), ("launcher", tmp_path / "launcher.log"))
        if path.exists()
    )


def first_log_times(path: Path, topics: set[str]) -> dict[str, int]:
    """The log time of each topic's first message in the log at ``path``."""
    out: dict[str, int] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for topic in topics:
            for _, _, message in reader.iter_messages(topics=[topic], log_time_order=True):
                out[topic] = message.log_time
                break
    return out


def _layout_topics(node) -> set[str]:
    found: set[str] = set()
    if isinstance(node, dict):
        for value in node.values():
            found |= _layout_topics(value)
        for key in node:
            if isinstance(key, str) and key.startswith("/") and key.count("/") >= 2:
                found.add(key)
    elif isinstance(node, list):
        for value in node:
            found |= _layout_topics(value)
    elif isinstance(node, str) and node.startswith("/") and node.count("/") >= 2:
        found.add(node)
    return found


def test_a_bad_live_port_is_refused():
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "world.cli", "run", "--live", "70000"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and "--live: expected a port in 0-65535 (0: any free one), got '70000'" in proc.stderr
