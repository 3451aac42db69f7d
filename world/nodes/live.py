"""The live view of a run: ``python -m world.nodes.live --connect ... --run-id ID --port 8765`` (``rac run --live``).

A Foxglove WebSocket server (the foxglove-sdk package) on 127.0.0.1 that carries every topic of the run
with the same channel names and schemas as the MCAP log (``protocol.recording.topic_schema``): the scene,
the phi and phi_hat grids, the ground truth, the world's log lines, every robot's state and so on. Each
payload is decoded once, strictly, with its topic's record before it is forwarded as received; what does
not decode is counted and dropped. A client that subscribes late gets the latest message of that
channel at once (a scene replaces the whole picture, so the newest one is all it needs), then the stream.

Foxglove: "Open connection", "Foxglove WebSocket", ``ws://127.0.0.1:8765``, then import
``world/foxglove/layout.json``: the same layout works live and on the file.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections import Counter
from dataclasses import dataclass
from typing import Any

from agents.plugins import topics_of
from protocol.config import decode_scenario
from protocol.errors import RuntimeFailure, WireError
from protocol.keys import TOPICS, Keys, Topic, decode_topic, topic_of
from protocol.lifecycle import ExitStatus, configure_logging, on_stop_signals, parent_gone, pin_blas
from protocol.recording import topic_schema
from protocol.transport import AsyncInbox, Envelope, Transport, fetch_when_served
from protocol.wire import Limits

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765  # Foxglove's own default for a WebSocket connection
STOP_GRACE_S = 0.5
_STOP = object()


@dataclass(frozen=True)
class Subscribed:
    """A client subscribed to ``topic`` (from the server's thread)."""

    topic: str


class _Listener:
    """The server's callbacks: a subscription is handed to the node's loop, which replays the latest."""

    def __init__(self, inbox: AsyncInbox) -> None:
        self.inbox = inbox

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.inbox.deliver(Subscribed(channel.topic))


class LiveView:
    """Channels of a run's topics, made on their first message, and the latest message of each."""

    def __init__(self, keys: Keys, limits: Limits, context: Any, topics: tuple[Topic, ...] = TOPICS) -> None:
        self.keys = keys
        self.limits = limits
        self.topics = topics
        self.context = context
        self.channels: dict[str, Any] = {}
        self.latest: dict[str, tuple[bytes, int]] = {}
        self.counts: Counter = Counter()

    def _channel(self, topic: str, kind: Any) -> Any:
        import foxglove

        channel = self.channels.get(topic)
        if channel is None:
            name, data = topic_schema(kind)
            channel = foxglove.Channel(
                topic,
                message_encoding="json",
                context=self.context,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=data),
            )
            self.channels[topic] = channel
        return channel

    def forward(self, env: Envelope) -> str | None:
        """Decode (strictly) and forward one message; its topic, or None when it was not a valid one."""
        topic = self.keys.topic(env.key)
        found = topic_of(topic, self.topics) if topic is not None else None
        if topic is None or found is None:
            self.counts["rejected"] += 1
            return None
        try:
            decode_topic(topic, env.payload, self.limits, self.topics)
        except WireError as exc:
            self.counts["rejected"] += 1
            log.debug("not forwarded: %s", exc)
            return None
        self._channel(topic, found[0].kind).log(env.payload, log_time=env.received_ns)
        self.latest[topic] = (env.payload, env.received_ns)
        self.counts["forwarded"] += 1
        return topic

    def replay(self, topic: str) -> None:
        """The latest message of ``topic`` again, for a client that has just subscribed."""
        found = self.latest.get(topic)
        if found is not None:
            self.channels[topic].log(found[0], log_time=found[1])
            self.counts["replayed"] += 1


async def serve(
    transport: Transport,
    keys: Keys,
    limits: Limits,
    *,
    port: int,
    parent_pid: int | None = None,
    ready: Any = None,
    topics: tuple[Topic, ...] = TOPICS,
) -> Counter:
    """Serve the run on ws://127.0.0.1:``port`` until its stop message, a signal or the parent's death."""
    import foxglove

    inbox = AsyncInbox()
    on_stop_signals(lambda: inbox.deliver(_STOP))
    context = foxglove.Context()
    view = LiveView(keys, limits, context, topics)
    try:
        server = foxglove.start_server(
            name=f"rac {keys.run_id}", host="127.0.0.1", port=port, context=context, server_listener=_Listener(inbox)
        )
    except RuntimeError as exc:  # the SDK's FoxgloveError: the port is taken, say
        raise RuntimeFailure(f"cannot serve on 127.0.0.1:{port} ({exc})") from None
    handle = transport.subscribe(keys.everything, inbox.deliver)
    watcher = None
    if parent_pid is not None:
        watcher = asyncio.create_task(parent_gone(parent_pid))
        watcher.add_done_callback(lambda _: inbox.deliver(_STOP))
    print(f"live view on ws://127.0.0.1:{server.port} (Foxglove: open a Foxglove WebSocket connection)", flush=True)
    if ready is not None:
        ready(server.port)
    stop_key = keys.control("stop")
    try:
        stopping_at = None
        loop = asyncio.get_running_loop()
        while stopping_at is None or loop.time() < stopping_at:
            try:
                timeout = None if stopping_at is None else max(0.0, stopping_at - loop.time())
                async with asyncio.timeout(timeout):
                    item = await inbox.get()
            except TimeoutError:
                break
            if item is _STOP:
                stopping_at = stopping_at or loop.time()
            elif isinstance(item, Subscribed):
                view.replay(item.topic)
            elif isinstance(item, Envelope) and view.forward(item) == "/control/stop" and item.key == stop_key:
                stopping_at = loop.time() + STOP_GRACE_S
    finally:
        if watcher is not None:
            watcher.cancel()
        handle.close()
        server.stop()
    return view.counts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac live", description="A run, live, over the Foxglove WebSocket protocol.")
    p.add_argument("--connect", required=True, help="router endpoint (tcp/127.0.0.1:PORT)")
    p.add_argument("--run-id", required=True)
    p.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"port on 127.0.0.1 (default {DEFAULT_PORT}; 0: any free one)"
    )
    p.add_argument("--scenario-timeout", type=float, default=60.0)
    p.add_argument("--parent-pid", type=int)
    return p


def main(argv: list[str] | None = None) -> int:
    pin_blas()
    args = build_parser().parse_args(argv)
    configure_logging("live")
    from protocol.errors import ConfigError
    from protocol.zenoh_transport import ZenohTransport, check_endpoint

    try:
        check_endpoint(args.connect, what="--connect")
        keys = Keys(args.run_id)
        if not 0 <= args.port <= 65535:
            raise ConfigError("--port", "a port in 0-65535", args.port)
    except ConfigError as exc:
        print(f"rac live: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    try:
        transport = ZenohTransport(args.connect)
    except RuntimeFailure as exc:
        print(f"rac live: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    try:
        toml = fetch_when_served(transport, keys.scenario, keys.alive("world"), args.scenario_timeout)
        if toml is None:
            print(
                f"rac live: error: no scenario served on {keys.scenario} within {args.scenario_timeout} s",
                file=sys.stderr,
            )
            return ExitStatus.FAILED
        try:
            scenario = decode_scenario(toml)
            limits, topics = Limits.of(scenario), topics_of(scenario)
        except (WireError, ConfigError) as exc:
            print(f"rac live: error: the world served an unusable scenario ({exc})", file=sys.stderr)
            return ExitStatus.FAILED
        try:
            counts = asyncio.run(
                serve(transport, keys, limits, port=args.port, parent_pid=args.parent_pid, topics=topics)
            )
        except RuntimeFailure as exc:
            print(f"rac live: error: {exc}", file=sys.stderr)
            return ExitStatus.FAILED
    finally:
        transport.close()
    print(
        f"live view: {counts['forwarded']} messages forwarded, {counts['replayed']} replayed to late clients, "
        f"{counts['rejected']} rejected",
        flush=True,
    )
    return ExitStatus.OK


if __name__ == "__main__":
    sys.exit(main())
