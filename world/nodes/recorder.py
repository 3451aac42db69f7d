"""The recorder process: every message of a run's key space into ``logs/<run-id>.mcap``.

It closes the chunk in progress and flushes the file every ``--flush`` seconds, so a SIGKILL loses
at most that much; on a stop message, SIGTERM or SIGINT it drains what is still arriving for a moment,
writes its summary (counts, per-sender sequence gaps) and finishes the file with its index.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from protocol.config import scenario_from_dict, scenario_to_json, scenario_to_toml
from protocol.keys import Keys
from protocol.lifecycle import configure_logging, on_stop_signals, parent_gone, pin_blas
from protocol.recording import RunLogWriter
from protocol.transport import AsyncInbox, Envelope, Transport, fetch_when_served, wall_ns

log = logging.getLogger(__name__)

_STOP = object()


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def write_context(writer: RunLogWriter, scenario_toml: str) -> None:
    """The resolved scenario as metadata; the true field, the optimal reconstruction and the basis as
    attachments (computed here from the scenario: the LP comes from the cache the world filled)."""
    import tomllib

    from world.sim.truth import compute_truth

    scenario = scenario_from_dict(tomllib.loads(scenario_toml))
    writer.metadata("scenario", {"toml": scenario_to_toml(scenario, with_docs=False),
                                 "json": scenario_to_json(scenario)})
    truth = compute_truth(scenario)  # the launcher has filled the LP and k-means caches
    g = truth.geometry
    now = wall_ns()
    writer.attachment("phi.npy", "application/x-npy", npy_bytes(truth.phi_grid.astype("<f8")), unix_ns=now)
    writer.attachment("phi_optimal.npy", "application/x-npy", npy_bytes(truth.model_grid.astype("<f8")),
                      unix_ns=now)
    basis = {"cx": g.basis.cx.tolist(), "cy": g.basis.cy.tolist(), "sigma": g.basis.sigma,
             "scale": g.basis.scale, "grid_x": g.grid.xs.tolist(), "grid_y": g.grid.ys.tolist(),
             "region": g.region.vertices.tolist(), "a_optimal": truth.optimal.a.tolist(),
             "phi_eps_max": truth.optimal.phi_eps_max, "optimal_l2": truth.optimal.l2,
             "kmeans_cost": truth.kmeans_cost if np.isfinite(truth.kmeans_cost) else None}
    writer.attachment("basis.json", "application/json", json.dumps(basis).encode(), unix_ns=now)


class RecorderProcess:
    def __init__(self, transport: Transport, keys: Keys, path: Path, *, scenario_toml: str | None,
                 flush_interval: float = 1.0, stop_grace: float = 0.5, parent_pid: int | None = None) -> None:
        self.transport = transport
        self.keys = keys
        self.path = path
        self.scenario_toml = scenario_toml
        self.flush_interval = flush_interval
        self.stop_grace = stop_grace
        self.parent_pid = parent_pid

    async def run(self) -> dict:
        inbox = AsyncInbox()
        on_stop_signals(lambda: inbox.deliver(_STOP))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        stream = self.path.open("wb")
        writer = RunLogWriter(stream, self.keys)
        handles = []
        watcher = None
        try:
            writer.metadata("run", {"run_id": self.keys.run_id, "recorder_start_unix_ns": str(wall_ns())})
            if self.scenario_toml is not None:
                write_context(writer, self.scenario_toml)
            writer.flush()
            handles.append(self.transport.subscribe(self.keys.everything, inbox.deliver))
            handles.append(self.transport.declare_token(self.keys.alive("recorder")))
            if self.parent_pid is not None:
                watcher = asyncio.create_task(parent_gone(self.parent_pid))
                watcher.add_done_callback(lambda _: inbox.deliver(_STOP))
            await self._record(inbox, writer)
        finally:
            if watcher is not None:
                watcher.cancel()
            for h in reversed(handles):
                h.close()
            summary = writer.summary()
            writer.finish()
            stream.close()
        log.info("recorded %d messages (%d bytes) to %s; %d sequence gaps, %d rejected", summary["messages"],
                 summary["bytes"], self.path, summary["total_gaps"], summary["rejected"])
        return summary

    async def _record(self, inbox: AsyncInbox, writer: RunLogWriter) -> None:
        stop_key = self.keys.control("stop")
        next_flush = time.monotonic() + self.flush_interval
        stopping_at: float | None = None
        while True:
            now = time.monotonic()
            deadline = next_flush if stopping_at is None else min(next_flush, stopping_at)
            try:
                async with asyncio.timeout(max(0.0, deadline - now)):
                    item = await inbox.get()
            except TimeoutError:
                item = None
            if item is _STOP:
                stopping_at = time.monotonic() + min(self.stop_grace, 0.2)
            elif isinstance(item, Envelope):
                writer.write(item)
                if item.key == stop_key and stopping_at is None:
                    stopping_at = time.monotonic() + self.stop_grace
                    writer.metadata("stop", {"received_unix_ns": str(item.received_ns)})
            now = time.monotonic()
            if now >= next_flush:
                writer.flush()
                next_flush = now + self.flush_interval
            if stopping_at is not None and now >= stopping_at:
                return


def main(argv: list[str] | None = None) -> int:
    pin_blas()
    p = argparse.ArgumentParser(prog="rac recorder", description="Record a run's traffic to MCAP.")
    p.add_argument("--connect", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--out", help="MCAP file (default: logs/<run-id>.mcap)")
    p.add_argument("--flush", type=float, default=1.0, help="seconds between flushes (default 1)")
    p.add_argument("--scenario-timeout", type=float, default=60.0,
                   help="wall seconds to wait for the world to serve the scenario")
    p.add_argument("--parent-pid", type=int)
    args = p.parse_args(argv)
    configure_logging("recorder")
    from protocol.errors import ConfigError, RuntimeFailure
    from protocol.zenoh_transport import ZenohTransport, check_endpoint

    try:
        check_endpoint(args.connect, what="--connect")
        keys = Keys(args.run_id)
    except (ConfigError, ValueError) as exc:
        print(f"rac recorder: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"logs/{args.run_id}.mcap")
    try:
        transport = ZenohTransport(args.connect)
    except RuntimeFailure as exc:
        print(f"rac recorder: error: {exc}", file=sys.stderr)
        return 1
    try:
        reply = fetch_when_served(transport, keys.scenario, keys.alive("world"), args.scenario_timeout)
        toml = reply.decode() if reply is not None else None
        if toml is None:
            print(f"rac recorder: error: no scenario served on {keys.scenario} within {args.scenario_timeout} s",
                  file=sys.stderr)
            return 1
        summary = asyncio.run(RecorderProcess(transport, keys, out, scenario_toml=toml, flush_interval=args.flush,
                                              parent_pid=args.parent_pid).run())
    finally:
        transport.close()
    print(json.dumps({"path": str(out), **{k: v for k, v in summary.items() if k != "per_topic"}}))
    return 0


if __name__ == "__main__":
    from protocol.lifecycle import run_main

    sys.exit(run_main(main, "recorder"))
