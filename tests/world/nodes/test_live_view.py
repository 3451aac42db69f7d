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
