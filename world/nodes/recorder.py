"""The recorder process: every message of a run's key space into ``logs/<run-id>.mcap``.

It asks the world for the resolved scenario and the run's context (the true field and the basis, which
it attaches), decodes every payload with its topic's strict decoder (what does not decode is kept whole
on ``/_recorder/rejected``), closes the chunk in progress and flushes the file every ``--flush``
seconds, so a SIGKILL loses at most that much. Messages wait in one buffer, taken every ``DRAIN_S``
(a wake-up per message would cost more CPU than writing it); when the buffer is full the transport
stops reading, and senders wait rather than lose anything. On a valid stop message, SIGTERM or SIGINT it drains what
is still arriving for a moment, writes its summary (counts, per-sender sequence gaps) and finishes the
file with its index. If the disk refuses a write (full, EIO) it says so on ``recorder/status``, with
how far the log is safely on disk, and exits with status 1: a run never goes on unrecorded.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from agents.plugins import topics_of
from protocol.config import decode_scenario, scenario_to_json, scenario_to_toml
from protocol.errors import WireError
from protocol.keys import Keys
from protocol.lifecycle import ExitStatus, configure_logging, on_stop_signals, parent_gone, pin_blas
from protocol.log_records import (
    RecorderSummary,
    RunContext,
)
from protocol.recording import RunLogWriter
from protocol.records import StopMsg
from protocol.transport import AsyncInbox, Buffer, Envelope, Transport, fetch_when_served, wall_ns
from protocol.wire import Limits, decode, encode

log = logging.getLogger(__name__)

_STOP = object()
DRAIN_S = 0.02  # wall seconds between two takes of the buffer
REPORT_WAIT_PER_ROBOT_S = 0.05  # after the stop, how long the last reports may keep coming, per robot ...
REPORT_WAIT_MAX_S = 5.0  # ... and at most
BUFFER = 1 << 17  # messages; about 20 s of a 100-robot run
CONTEXT_TIMEOUT_S = 10.0  # wall seconds the world has to serve the run context (the field and the basis)


class RecorderFailed(Exception):
    """The log cannot be written any more (the disk is full, an I/O error)."""


def _describe(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0, "")
    return f"{name + ': ' if name else ''}{exc.strerror or exc}"


class RecorderProcess:
    def __init__(
        self,
        transport: Transport,
        keys: Keys,
        path: Path,
        *,
        scenario_toml: bytes,
        context: RunContext | None,
        flush_interval: float = 1.0,
        stop_grace: float = 0.5,
        parent_pid: int | None = None,
        wall: Callable[[], int] = wall_ns,
    ) -> None:
        self.transport = transport
        self.wall = wall
        self.keys = keys
        self.path = path
        self.scenario = decode_scenario(scenario_toml)  # WireError for an unusable one
        self.limits = Limits.of(self.scenario)
        self.topics = topics_of(self.scenario)  # ConfigError for an algorithm not installed here
        self.context = context
        self.flush_interval = flush_interval
        self.stop_grace = stop_grace
        self.parent_pid = parent_pid
        self.summary: RecorderSummary | None = None

    async def run(self) -> RecorderSummary:
        inbox = AsyncInbox()
        on_stop_signals(lambda: inbox.deliver(_STOP))
        handles = []
        watcher = None
        writer: RunLogWriter | None = None
        stream = None
        try:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                stream = self.path.open("xb")  # a log is never replaced
                writer = RunLogWriter(stream, limits=self.limits, topics=self.topics)
                writer.metadata("run", {"run_id": self.keys.run_id, "recorder_start_unix_ns": str(self.wall())})
                writer.context(
                    scenario_to_toml(self.scenario, with_docs=False),
                    scenario_to_json(self.scenario),
                    self.context,
                    unix_ns=self.wall(),
                )
                writer.flush()
            except OSError as exc:
                raise RecorderFailed(f"cannot write {self.path}: {_describe(exc)}") from None
            everything = self.transport.subscribe_buffered(self.keys.everything, capacity=BUFFER)
            handles.append(everything)
            handles.append(self.transport.declare_token(self.keys.alive("recorder")))
            if self.parent_pid is not None:
                watcher = asyncio.create_task(parent_gone(self.parent_pid))
                watcher.add_done_callback(lambda _: inbox.deliver(_STOP))
            await self._record(inbox, everything, writer)
            try:
                self.summary = writer.finish(path=str(self.path))
                stream.close()
            except OSError as exc:
                raise RecorderFailed(f"cannot finish {self.path}: {_describe(exc)}") from None
            self._announce(self.summary)
        except RecorderFailed as exc:
            self.summary = (
                writer.summary("failed", error=str(exc), path=str(self.path))
                if writer is not None
                else RecorderSummary.failed(str(exc), str(self.path))
            )
            log.error("%s", exc)
            self._announce(self.summary)
        finally:
            if watcher is not None:
                watcher.cancel()
            for h in reversed(handles):
                h.close()
            if stream is not None and not stream.closed:
                try:
                    stream.close()
                except OSError:
                    pass  # the failure is already reported
        s = self.summary
        log.info(
            "recorder %s: %d messages (%d bytes) to %s; %d sequence gaps, %d rejected",
            s.status,
            s.messages,
            s.bytes,
            self.path,
            s.sequences.total_gaps,
            s.rejected,
        )
        return s

    def _announce(self, summary: RecorderSummary) -> None:
        """The recorder's outcome on recorder/status, for the launcher (best effort: it may be gone)."""
        try:
            self.transport.publish(self.keys.recorder_status, encode(summary), seq=0, stamp_ns=self.wall())
        except Exception as exc:  # noqa: BLE001 - the outcome is also on stdout and in the exit status
            log.warning("could not announce the recorder's outcome: %s", exc)

    async def _record(self, inbox: AsyncInbox, everything: Buffer, writer: RunLogWriter) -> None:
        stop_key = self.keys.control("stop")
        loop = asyncio.get_running_loop()
        next_flush = loop.time() + self.flush_interval
        stopping_at: float | None = None
        stopped_at: float | None = None  # when the valid stop message arrived
        while True:
            deadline = loop.time() + DRAIN_S if stopping_at is None else min(loop.time() + DRAIN_S, stopping_at)
            try:
                async with asyncio.timeout_at(deadline):
                    if await inbox.get() is _STOP and stopping_at is None:
                        stopping_at = loop.time() + min(self.stop_grace, 0.2)
            except TimeoutError:
                pass
            try:
                arrived = everything.drain()
                for env in arrived:
                    writer.write(env, self.keys)
                    if env.key == stop_key and stopping_at is None and _valid_stop(env, self.limits):
                        stopped_at = loop.time()
                        writer.metadata("stop", {"received_unix_ns": str(env.received_ns)})
                if stopped_at is not None and arrived:
                    stopping_at = stop_deadline(stopped_at, loop.time(), self.stop_grace, self.limits.n)
                if loop.time() >= next_flush:
                    writer.flush()
                    next_flush = loop.time() + self.flush_interval
            except OSError as exc:
                raise RecorderFailed(f"cannot write {self.path}: {_describe(exc)}") from None
            if stopping_at is not None and loop.time() >= stopping_at:
                return


def stop_deadline(stopped_at: float, last_arrival: float, grace: float, robots: int) -> float:
    """When to finish after a valid stop: ``grace`` after it, and ``grace`` after the latest message while
    messages keep coming (the robots' last states and runtime reports), up to a wait that grows with the team:
    100 robots on 2 cores take seconds to send theirs. Up to 10 robots, just ``grace`` after the stop."""
    cap = stopped_at + max(grace, min(REPORT_WAIT_MAX_S, REPORT_WAIT_PER_ROBOT_S * robots))
    return min(cap, max(stopped_at, last_arrival) + grace)


def _valid_stop(env: Envelope, limits: Limits) -> bool:
    try:
        decode(StopMsg, env.payload, limits)
    except WireError:
        return False
    return True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac recorder", description="Record a run's traffic to MCAP.")
    p.add_argument("--connect", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--out", help="MCAP file (default: logs/<run-id>.mcap)")
    p.add_argument("--flush", type=float, default=1.0, help="seconds between flushes (default 1)")
    p.add_argument(
        "--scenario-timeout", type=float, default=60.0, help="wall seconds to wait for the world to serve the scenario"
    )
    p.add_argument("--parent-pid", type=int)
    return p


def main(argv: list[str] | None = None) -> int:
    pin_blas()
    args = build_parser().parse_args(argv)
    configure_logging("recorder")
    from protocol.errors import ConfigError, RuntimeFailure
    from protocol.zenoh_transport import ZenohTransport, check_endpoint

    try:
        check_endpoint(args.connect, what="--connect")
        keys = Keys(args.run_id)
    except ConfigError as exc:
        print(f"rac recorder: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    out = Path(args.out or f"logs/{args.run_id}.mcap")
    try:
        transport = ZenohTransport(args.connect)
    except RuntimeFailure as exc:
        print(f"rac recorder: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    try:
        toml = fetch_when_served(transport, keys.scenario, keys.alive("world"), args.scenario_timeout)
        if toml is None:
            print(
                f"rac recorder: error: no scenario served on {keys.scenario} within {args.scenario_timeout} s",
                file=sys.stderr,
            )
            return ExitStatus.FAILED
        raw = transport.query(keys.context, timeout=CONTEXT_TIMEOUT_S)
        context = None
        if raw is None:
            log.warning(
                "no run context from the world on %s within %g s; the log goes without the true field and the "
                "basis (the scenario is recorded)",
                keys.context,
                CONTEXT_TIMEOUT_S,
            )
        else:
            try:
                context = decode(RunContext, raw, None)
            except WireError as exc:
                log.warning("the world served an unusable run context (%s); the log goes without attachments", exc)
        try:
            recorder = RecorderProcess(
                transport,
                keys,
                out,
                scenario_toml=toml,
                context=context,
                flush_interval=args.flush,
                parent_pid=args.parent_pid,
            )
        except (WireError, ConfigError) as exc:
            print(f"rac recorder: error: the world served an unusable scenario ({exc})", file=sys.stderr)
            return ExitStatus.FAILED
        summary = asyncio.run(recorder.run())
    finally:
        transport.close()
    print(encode(summary).decode())
    if summary.status != "finished":
        print(f"rac recorder: error: {summary.error}", file=sys.stderr)
        return ExitStatus.FAILED
    return ExitStatus.OK


if __name__ == "__main__":
    from protocol.lifecycle import run_main

    sys.exit(run_main(main, "recorder"))
