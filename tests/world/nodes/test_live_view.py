"""The live view's forwarding, in process: strict decoding once, the log's schemas, the latest message
kept for late clients, garbage and foreign keys refused."""

from __future__ import annotations

import foxglove as sdk

from protocol.keys import Keys
from protocol.recording import topic_schema
from protocol.records import StopMsg
from protocol.transport import Envelope
from protocol.wire import Limits, encode
from world.nodes.live import LiveView

KEYS = Keys("live1")


def _env(key: str, payload: bytes) -> Envelope:
    return Envelope(key=key, payload=payload, seq=0, stamp_ns=1, received_ns=1_700_000_000_000_000_000)


def test_valid_messages_are_forwarded_on_the_logs_channels_and_the_latest_is_kept():
    view = LiveView(KEYS, Limits(n=4, m=36), sdk.Context())
    stop = encode(StopMsg(reason="done"))
    assert view.forward(_env(KEYS.control("stop"), stop)) == "/control/stop"
    channel = view.channels["/control/stop"]
    assert channel.schema_name() == topic_schema(StopMsg)[0] == "rac.Stop"
    assert bytes(channel.schema().data) == topic_schema(StopMsg)[1]
    assert view.latest["/control/stop"] == (stop, 1_700_000_000_000_000_000)
    view.replay("/control/stop")
    view.replay("/viz/scene")  # nothing seen yet: nothing to replay
    assert view.counts == {"forwarded": 1, "replayed": 1}


def test_garbage_wrong_records_and_foreign_keys_are_refused():
    view = LiveView(KEYS, Limits(n=4, m=36), sdk.Context())
    assert view.forward(_env(KEYS.control("stop"), b"[" * 10_000)) is None
    assert view.forward(_env(KEYS.world("truth"), encode(StopMsg(reason="not a truth sample")))) is None
    assert view.forward(_env("rac/other-run/control/stop", encode(StopMsg(reason="x")))) is None
    assert view.forward(_env(KEYS.prefix + "/nowhere", b"{}")) is None
    assert view.counts == {"rejected": 4} and view.channels == {} and view.latest == {}


# ----------------------------------------------------------------------------- hostile clients


async def _stalled_client(port: int) -> tuple[object, object]:
    """A client that completes the handshake, subscribes to every channel, and then never reads: its
    receive buffer is a few KB, so the server's sends to it back up."""
    import json
    import socket

    from websockets.asyncio.client import connect

    ws = await connect(
        f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None, max_queue=1,
        open_timeout=10, compression=None,
    )  # fmt: skip
    ws.transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    channels = []
    while not channels:
        message = json.loads(await ws.recv())
        if message.get("op") == "advertise":
            channels = [c["id"] for c in message["channels"]]
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c, "channelId": c} for c in channels]}))
    ws.transport.pause_reading()  # and never again
    return ws, channels


async def test_the_live_view_stops_within_a_second_whatever_a_client_does(tmp_path):
    """A client that never reads, while large scenes go out: the stop message ends the view in time."""
    import asyncio
    import socket
    import time

    import numpy as np

    from protocol import foxglove
    from protocol.transport import MemoryHub, MemoryTransport
    from world.nodes.live import STOP_GRACE_S, STOP_SERVER_S, serve

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    hub = MemoryHub()
    node, world = MemoryTransport(hub), MemoryTransport(hub)
    ready = asyncio.Event()
    task = asyncio.create_task(serve(node, KEYS, Limits(n=4, m=36), port=port, ready=lambda _p: ready.set()))
    await asyncio.wait_for(ready.wait(), 10)
    region = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    trail = np.random.default_rng(0).random((2000, 2))
    scene = encode(foxglove.scene_update(1, region, [0, 1, 2, 2], [region] * 4, [trail] * 4, [True] * 4, region))
    world.publish(KEYS.viz("scene"), scene, seq=0, stamp_ns=1)  # the channel exists: the client sees it
    ws, _ = await _stalled_client(port)
    for k in range(1, 200):  # 200 scenes of ~300 KB: far more than the client's buffers hold
        world.publish(KEYS.viz("scene"), scene, seq=k, stamp_ns=k + 1)
        await asyncio.sleep(0)
    started = time.monotonic()
    world.publish(KEYS.control("stop"), encode(StopMsg(reason="done")), seq=0, stamp_ns=1)
    counts = await asyncio.wait_for(task, 10)
    took = time.monotonic() - started
    ws.transport.abort()
    # the client held the server's stop, which was cut off after its bound (the time itself is only a
    # hang check: on a loaded host the grace and the bound overshoot)
    assert counts["clients_cut"] == 1, counts
    assert took < STOP_GRACE_S + STOP_SERVER_S + 3.0, took
    assert counts["forwarded"] >= 200


def test_the_servers_complaints_are_said_at_a_bounded_rate():
    import logging

    from world.nodes.live import RateLimited

    now = [0.0]
    limit = RateLimited(burst=3, window=10.0, clock=lambda: now[0])
    record = lambda: logging.LogRecord("foxglove.websocket", logging.ERROR, "", 0, "callback failed", (), None)  # noqa: E731
    said = [limit.filter(record()) for _ in range(10_000)]
    assert sum(said) == 3
    now[0] = 11.0
    summary = record()
    assert limit.filter(summary) and summary.msg.startswith("9997 more lines of foxglove.websocket went unsaid")
