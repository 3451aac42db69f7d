"""The world process: it steps the dynamics at a fixed tick, tells each robot what it observes, and
publishes the ground truth, while the robots run in their own processes.

It serves the resolved scenario and the run's context (the true field and the basis, for the log's
attachments), waits on a liveliness barrier until every robot and the recorder are connected, publishes
the start time, and then ticks: it applies each robot's latest command (zeroed after
``network.command_timeout``), reads the sensors, recomputes the Voronoi graph, sends one observation per
live robot, and notices a robot's process dying from its liveliness token. It reports ticks it could not
keep to time. Every payload it receives is decoded once, strictly, in ``_handle``; losing every robot
ends the run with a final status that says so.

It wakes once a tick: the robots' commands and states wait in buffers and are taken in, in arrival
order, at the start of each tick (a command applies from the tick after it arrives either way).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np

from agents.core import PHASE_MODE
from protocol import foxglove
from protocol.clock import RunClock
from protocol.config import load_scenario, scenario_to_toml
from protocol.errors import ConfigError, WireError
from protocol.keys import Keys
from protocol.lifecycle import ExitStatus, configure_logging, on_stop_signals, parent_gone, pin_blas
from protocol.records import CommandMsg, StartMsg, StatusMsg, StopMsg, TruthMsg, WorldSummary
from protocol.scenario import Scenario
from protocol.transport import AsyncInbox, Buffer, Envelope, Transport, wall_ns
from protocol.wire import Limits, decode, encode
from world.sim.model import WorldModel
from world.sim.resolve import resolve_scenario
from world.sim.truth import Truth, compute_truth, run_context

log = logging.getLogger(__name__)

START_MARGIN_S = 0.5  # wall seconds between the start message and t = 0
TRAIL_POINTS = 120
ROBOT_BUFFER = 65536  # commands and states held between two ticks before the transport stops reading
_STOP = object()


class WorldProcess:
    def __init__(
        self,
        scenario: Scenario,
        truth: Truth,
        transport: Transport,
        keys: Keys,
        *,
        expect_recorder: bool = True,
        parent_pid: int | None = None,
        wall: Callable[[], int] = wall_ns,
    ) -> None:
        if scenario.network.speedup == "auto":
            raise ConfigError(
                "network.speedup", "a number (rac run resolves 'auto' before it starts the world)", "auto"
            )
        self.scenario = resolve_scenario(scenario, truth)
        self.wall = wall
        self.truth = truth
        self.transport = transport
        self.keys = keys
        self.expect_recorder = expect_recorder
        self.parent_pid = parent_pid
        self.model = WorldModel(self.scenario, truth)
        self.n = self.scenario.robots.count
        self.limits = Limits.of(self.scenario)
        self.clock: RunClock | None = None
        self.seq: Counter = Counter()
        self.counts: Counter = Counter()
        self.alive_tokens: set[tuple[str, int | None]] = set()
        self.missed_ticks = 0
        self.worst_lateness = 0.0
        self.trails = [deque(maxlen=TRAIL_POINTS) for _ in range(self.n)]
        self.last_sample: TruthMsg | None = None
        self.outcome = "running"
        self._from_robots: list[Buffer] = []

    # -- publishing

    def _stamp(self, t: float) -> int:
        assert self.clock is not None
        return self.clock.unix_ns(t)

    def publish(self, key: str, record: msgspec.Struct, *, stamp_ns: int | None = None) -> None:
        """Stamped by the world's clock: the run's true time once it has started, the wall clock before."""
        payload = encode(record)
        seq = self.seq[key]
        self.seq[key] += 1
        if stamp_ns is None:
            stamp_ns = self._stamp(self.model.t) if self.clock is not None else self.wall()
        self.transport.publish(key, payload, seq=seq, stamp_ns=stamp_ns)

    def status(self, status: str, **extra) -> None:
        self.publish(self.keys.world("status"), StatusMsg(status=status, t=self.model.t, **extra))

    def log_line(self, level: str, message: str) -> None:
        getattr(log, level if level != "fatal" else "critical")(message)
        stamp = self._stamp(self.model.t) if self.clock is not None else self.wall()
        self.publish(self.keys.world("log"), foxglove.log_line(stamp, level, message, name="world"), stamp_ns=stamp)

    # -- the run

    async def run(self) -> dict:
        inbox = AsyncInbox()
        on_stop_signals(lambda: inbox.deliver(_STOP))
        toml = scenario_to_toml(self.scenario, with_docs=False).encode()
        context = encode(run_context(self.truth))
        handles = [
            self.transport.serve(self.keys.scenario, lambda: (toml, 0, self.wall())),
            self.transport.serve(self.keys.context, lambda: (context, 0, self.wall())),
            self.transport.subscribe(self.keys.control("stop"), inbox.deliver),
            self.transport.watch_tokens(self.keys.alive_all, lambda k, up: inbox.deliver(("token", k, up))),
            self.transport.declare_token(self.keys.alive("world")),
        ]
        self._from_robots = [
            self.transport.subscribe_buffered(self.keys.robots(kind), capacity=ROBOT_BUFFER)
            for kind in ("cmd", "state")
        ]
        handles += self._from_robots
        watcher = None
        if self.parent_pid is not None:
            watcher = asyncio.create_task(parent_gone(self.parent_pid))
            watcher.add_done_callback(lambda _: inbox.deliver(_STOP))
        try:
            if not await self._barrier(inbox):
                self.outcome = "startup timeout"
                self.status("failed", reason=self.outcome)
                return self.summary()
            start_ns = self.wall() + int(START_MARGIN_S * 1e9)
            self.clock = RunClock(start_ns, self.scenario.network.speedup, wall_ns=self.wall)
            start = StartMsg(start_unix_ns=start_ns, speedup=self.scenario.network.speedup, run_id=self.keys.run_id)
            start_bytes = encode(start)
            # a robot restarted mid-run asks for the start: served from now on
            handles.append(self.transport.serve(self.keys.control("start"), lambda: (start_bytes, 0, start_ns)))
            self.publish(self.keys.control("start"), start)
            self.status("running", start_unix_ns=start_ns)
            for i in range(self.n):
                self.transport.advertise(self.keys.observation(i))
            await self._ticks(inbox)
            final = "done" if self.outcome in ("converged", "time limit", "stopped") else "failed"
            if final == "failed":
                self.log_line("error", self.outcome)
            self.status(final, reason=self.outcome, summary=self.summary())
            self.publish(self.keys.control("stop"), StopMsg(reason=self.outcome))
            return self.summary()
        finally:
            if watcher is not None:
                watcher.cancel()
            for h in reversed(handles):
                h.close()

    def _is_stop(self, item: object) -> bool:
        """SIGTERM, the launcher's death, or a stop message that decodes (garbage on the key changes nothing)."""
        if item is _STOP:
            return True
        if not isinstance(item, Envelope) or item.key != self.keys.control("stop"):
            return False
        try:
            decode(StopMsg, item.payload, self.limits)
        except WireError as exc:
            self._reject(item.key, str(exc))
            return False
        return True

    def _expected(self) -> set[tuple[str, int | None]]:
        want = {("robot", i) for i in range(self.n)}
        if self.expect_recorder:
            want.add(("recorder", None))
        return want

    async def _barrier(self, inbox: AsyncInbox) -> bool:
        """Wait until every robot and the recorder hold their liveliness tokens."""
        timeout = self.scenario.network.startup_timeout
        self.status("waiting", expect=self.n)
        try:
            async with asyncio.timeout(timeout):
                while not self._expected() <= self.alive_tokens:
                    item = await inbox.get()
                    if self._is_stop(item):
                        self.outcome = "stopped"
                        return False
                    self._handle(item)
        except TimeoutError:
            missing = sorted(self._expected() - self.alive_tokens, key=str)
            self.log_line("error", f"startup: after {timeout} s still waiting for {missing}")
            return False
        return True

    async def _ticks(self, inbox: AsyncInbox) -> None:
        assert self.clock is not None
        s = self.scenario
        dt = s.run.dt
        total = int(round(s.run.duration / dt))
        sample_every = max(1, int(round(s.truth.metrics_interval / dt)))
        viz_every = max(1, int(round(s.network.viz_interval / dt)))
        tick = 0
        while True:
            # tick 0's observations go out at once, ahead of t = 0: the start state is known, and the
            # robots' first commands then arrive in time for tick 1, however slow their first step
            if tick > 0 and not await self._wait(inbox, self.clock.wall_delay(tick * dt)):
                self.outcome = "stopped"
                return
            late = self.clock.true_now() - tick * dt
            self.worst_lateness = max(self.worst_lateness, late)
            if late > dt / 2:
                self.missed_ticks += 1
                if self.missed_ticks in (1, 10, 100) or self.missed_ticks % 1000 == 0:
                    self.log_line(
                        "warning",
                        f"tick {tick} started {late * 1e3:.0f} ms (simulated) late; "
                        f"{self.missed_ticks} ticks missed so far",
                    )
            self._take_in_robots()
            converged = s.run.stop_on_convergence and self.model.converged()
            if tick > 0 and not converged:
                self.model.advance()
            for i in np.flatnonzero(self.model.alive):
                self.trails[i].append(self.model.positions[i].copy())
            t = self.model.t
            if not converged:
                for obs in self.model.observations():
                    self.publish(self.keys.observation(obs.robot), obs, stamp_ns=self._stamp(t))
            done = converged or self.model.tick >= total or not self.model.alive.any()
            if self.model.tick % sample_every == 0 or done:
                self.last_sample = self.model.sample(converged=converged, missed_ticks=self.missed_ticks)
                self.publish(self.keys.world("truth"), self.last_sample, stamp_ns=self._stamp(t))
            if self.model.tick % viz_every == 0 or done:
                self._viz(t)
            if done:
                self.outcome = (
                    "converged"
                    if converged
                    else "time limit"
                    if self.model.tick >= total
                    else f"every robot is gone at t = {self.model.t:.2f} s"
                )
                return
            tick += 1

    async def _wait(self, inbox: AsyncInbox, delay: float) -> bool:
        """Handle messages until ``delay`` wall seconds have passed; False on a stop."""
        try:
            async with asyncio.timeout(delay):
                while True:
                    item = await inbox.get()
                    if self._is_stop(item):
                        return False
                    self._handle(item)
        except TimeoutError:
            return True

    # -- inputs

    def _take_in_robots(self) -> None:
        """Every command and state that arrived since the last tick, in arrival order."""
        waiting = [env for buffer in self._from_robots for env in buffer.drain()]
        waiting.sort(key=lambda env: env.received_ns)
        for env in waiting:
            self._handle(env)

    def _handle(self, item: object) -> None:
        if isinstance(item, tuple) and item[0] == "token":
            self._on_token(item[1], item[2])
            return
        assert isinstance(item, Envelope)
        parsed = self.keys.parse_robot(item.key)
        if parsed is None or parsed[0] >= self.n:
            self._reject(item.key, "unknown robot id")
            return
        robot, kind = parsed
        if kind not in ("cmd", "state"):
            self._reject(item.key, "not a key the world reads")
            return
        try:
            msg = decode(CommandMsg if kind == "cmd" else self.model.algorithm.state, item.payload, self.limits)
        except WireError as exc:
            self._reject(item.key, str(exc))
            return
        if msg.robot != robot:
            self._reject(item.key, f"claims to be robot {msg.robot}")
            return
        if isinstance(msg, CommandMsg):
            self.model.on_command(msg, now=self.model.t)
        else:
            self.model.on_state(msg)
        self.counts[kind] += 1

    def _on_token(self, key: str, up: bool) -> None:
        parsed = self.keys.parse_alive(key) if key else None
        if parsed is None:
            return
        if up:
            self.alive_tokens.add(parsed)
            role, i = parsed
            if role == "robot" and i is not None and i < self.n and not self.model.alive[i] and self.clock:
                self.model.revive_robot(i)
                self.log_line("info", f"robot {i}'s process is back; it rejoins at t = {self.model.t:.2f} s")
            return
        self.alive_tokens.discard(parsed)
        role, i = parsed
        if role == "robot" and i is not None and i < self.n and self.model.alive[i] and self.clock is not None:
            self.model.drop_robot(i)
            self.log_line(
                "warning",
                f"robot {i}'s process is gone (liveliness); it leaves the topology at t = {self.model.t:.2f} s",
            )

    def _reject(self, key: str, reason: str) -> None:
        short = reason.split(":")[0]
        self.counts[f"rejected:{short}"] += 1
        n = self.counts[f"rejected:{short}"]
        if n == 1 or n % 100 == 0:
            self.log_line("warning", f"rejected a message on {key[:200]}: {reason[:300]} ({n} so far)")

    # -- Foxglove

    def _viz(self, t: float) -> None:
        stamp = self._stamp(t)
        m = self.model
        modes = [(-1 if i not in m.latest else int(PHASE_MODE[m.latest[i].phase])) for i in range(self.n)]
        cells = [c.vertices for c in m.cells]
        self.publish(
            self.keys.viz("scene"),
            foxglove.scene_update(
                stamp,
                m.positions,
                modes,
                cells,
                [np.array(tr) for tr in self.trails],
                m.alive.tolist(),
                m.region.vertices,
            ),
            stamp_ns=stamp,
        )
        g = self.truth.geometry.grid
        step = max(1, g.xs.size // 100)
        origin = (g.xs[0] - g.dx / 2, g.ys[0] - g.dy / 2)
        cell = (g.dx * step, g.dy * step)
        if m.tick % max(1, int(round(10.0 / self.scenario.run.dt))) == 0:
            self.publish(
                self.keys.viz("phi"),
                foxglove.grid(stamp, self.truth.phi_grid[::step, ::step], origin=origin, cell_size=cell),
                stamp_ns=stamp,
            )
        first = next((i for i in range(self.n) if i in m.latest), None)
        phi_hat = None
        if first is not None:
            phi_hat = m.algorithm.estimate(m.reader, m.latest[first], g.xs[::step], g.ys[::step])
        if phi_hat is not None:
            self.publish(
                self.keys.viz("phi_hat"),
                foxglove.grid(stamp, phi_hat, origin=origin, cell_size=cell, name="phi_hat"),
                stamp_ns=stamp,
            )

    def summary(self) -> WorldSummary:
        s = self.last_sample
        extra: dict[str, float | None] = {}
        if s is not None:
            alive = s.alive
            l2, errors = s.errors.l2[alive], s.centroid_error[alive]
            kmeans = self.truth.kmeans_cost
            extra = {
                "cost": s.cost,
                "cost_ratio": s.cost / kmeans if s.cost is not None and kmeans > 0 else None,
                "l2": float(l2.mean()) if l2.size and np.isfinite(l2).all() else None,
                "consensus": s.consensus,
                "max_centroid_error": float(errors.max()) if errors.size and np.isfinite(errors).all() else None,
            }
        return WorldSummary(
            outcome=self.outcome[:400],
            t=self.model.t,
            ticks=self.model.tick,
            missed_ticks=self.missed_ticks,
            worst_lateness_s=self.worst_lateness,
            zeroed_commands=self.model.zeroed_commands,
            received=dict(self.counts),
            alive=int(self.model.alive.sum()),
            **extra,
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac world", description="The world process of a run.")
    p.add_argument("--connect", required=True, help="router endpoint (tcp/127.0.0.1:PORT)")
    p.add_argument("--run-id", required=True)
    p.add_argument("--scenario", help="scenario TOML (default: the defaults)")
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[])
    p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")
    p.add_argument("--parent-pid", type=int)
    return p


def main(argv: list[str] | None = None) -> int:
    pin_blas()
    args = build_parser().parse_args(argv)
    configure_logging("world")
    from protocol.errors import ConfigError, FieldDataError, RuntimeFailure
    from protocol.zenoh_transport import ZenohTransport, check_endpoint

    try:
        check_endpoint(args.connect, what="--connect")
        keys = Keys(args.run_id)
        scenario = load_scenario(args.scenario, args.overrides)
        if scenario.network.speedup == "auto":
            raise ConfigError(
                "network.speedup", "a number (rac run resolves 'auto' before it starts the world)", "auto"
            )
        base = Path(args.scenario).resolve().parent if args.scenario else None
        truth = compute_truth(scenario, base_dir=base)
    except (ConfigError, FieldDataError) as exc:
        print(f"rac world: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    try:
        transport = ZenohTransport(args.connect)
    except RuntimeFailure as exc:
        print(f"rac world: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    try:
        world = WorldProcess(
            scenario, truth, transport, keys, expect_recorder=not args.no_recorder, parent_pid=args.parent_pid
        )
        summary = asyncio.run(world.run())
    finally:
        transport.close()
    print(encode(summary).decode())
    if summary.outcome == "converged":
        return ExitStatus.OK
    if summary.outcome == "time limit":
        return ExitStatus.NOT_CONVERGED
    return ExitStatus.FAILED


if __name__ == "__main__":
    from protocol.lifecycle import run_main

    sys.exit(run_main(main, "world"))
