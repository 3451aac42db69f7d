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
import os
import sys
import threading
import time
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
STOP_SERVER_S = 0.5  # the server's own shutdown gets this long; a client that never reads cannot hold it
BACKLOG = 256  # messages buffered per client: a slow one loses the oldest, it costs no more memory
REPLAY_EVERY_S = 0.5  # a client's subscriptions replay a topic's latest message at most this often
LOG_BURST, LOG_WINDOW_S = 20, 10.0  # at most this many of the server's lines a window; the rest are counted
_STOP = object()


@dataclass(frozen=True)
class Subscribed:
    """A client subscribed to ``topic`` (from the server's thread)."""

    client: int
    topic: str


def _listener(inbox: AsyncInbox) -> Any:
    """The server's callbacks, every one of the SDK's (the SDK logs an error for each it cannot call): a
    subscription is handed to the node's loop, which replays the latest; the rest are ignored."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            inbox.deliver(Subscribed(client.id, channel.topic))

        def on_unsubscribe(self, client: Any, channel: Any) -> None:
            return None

    return Listener()


class RateLimited(logging.Filter):
    """At most ``burst`` records a ``window`` (per logger), then one line a window saying how many went
    unsaid: a client that misbehaves on purpose cannot fill the disk with the server's complaints."""

    def __init__(self, burst: int = LOG_BURST, window: float = LOG_WINDOW_S, clock: Any = time.monotonic) -> None:
        super().__init__()
        self.burst, self.window, self.clock = burst, window, clock
        self.state: dict[str, list[float]] = {}  # logger -> [window start, said, unsaid]

    def filter(self, record: logging.LogRecord) -> bool:
        now = self.clock()
        start, said, unsaid = self.state.get(record.name, [now, 0, 0])
        if now - start >= self.window:
            if unsaid:
                record.msg, record.args = (
                    f"{unsaid:.0f} more lines of {record.name} went unsaid; now: {record.msg}",
                    record.args,
                )
            start, said, unsaid = now, 0, 0
        said += 1
        keep = said <= self.burst
        self.state[record.name] = [start, said, unsaid + (0 if keep else 1)]
        return keep


def _stop_within(server: Any, seconds: float) -> bool:
    """``server.stop()``, given ``seconds``: False if it is still waiting on a client then."""
    stopper = threading.Thread(target=server.stop, name="live-stop", daemon=True)
    stopper.start()
    stopper.join(seconds)
    return not stopper.is_alive()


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
            name=f"rac {keys.run_id}", host="127.0.0.1", port=port, context=context, server_listener=_listener(inbox),
            message_backlog_size=BACKLOG,
        )  # fmt: skip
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
    replayed: dict[tuple[int, str], float] = {}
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
                if loop.time() - replayed.get((item.client, item.topic), -REPLAY_EVERY_S) >= REPLAY_EVERY_S:
                    replayed[(item.client, item.topic)] = loop.time()
                    view.replay(item.topic)
            elif isinstance(item, Envelope) and view.forward(item) == "/control/stop" and item.key == stop_key:
                stopping_at = loop.time() + STOP_GRACE_S
    finally:
        if watcher is not None:
            watcher.cancel()
        handle.close()
        if not _stop_within(server, STOP_SERVER_S):
            view.counts["clients_cut"] += 1
            log.warning("a client did not let the server stop within %.1f s: it is cut off", STOP_SERVER_S)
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
    for handler in logging.getLogger().handlers:
        handler.addFilter(RateLimited())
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
    if counts["clients_cut"]:  # the SDK's threads still wait on that client: do not wait for them at exit
        logging.shutdown()
        os._exit(ExitStatus.OK)
    return ExitStatus.OK


if __name__ == "__main__":
    sys.exit(main())
