"""``rac run``: a Zenoh router, the world, the recorder and one process per robot, for one run.

The launcher resolves the scenario, starts every process (``ProcessGroup``), lets the world hold the
liveliness barrier and start the clock, and watches the run (``RunMonitor``): progress from the world's
ground truth, the router, world and recorder by liveness, the recorder's outcome. Process faults are
scheduled on the run's clock (``ProcessFaultScheduler``). It ends every process it started, by pid, when
the run ends, when a process it depends on fails, or on Ctrl-C / SIGTERM: first with a stop message,
then SIGTERM, then SIGKILL; after a router's death, at once. A run counts as converged only if its log
was finished and holds the world's final status.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

from agents.plugins import algorithm_of, checked
from protocol.config import replace_in, scenario_to_toml
from protocol.errors import ConfigError, Described, RuntimeFailure
from protocol.keys import Keys
from protocol.lifecycle import LEASE_ENV, ExitStatus, lease_for
from protocol.log_end import last_log_time, recorder_summary
from protocol.log_records import RecorderSummary
from protocol.records import (
    StopMsg,
)
from protocol.scenario import Scenario
from protocol.transport import wall_ns
from protocol.wire import encode
from protocol.zenoh_transport import ZenohTransport, check_endpoint, free_loopback_endpoint
from world.nodes.monitor import RunMonitor, Watched
from world.nodes.outputs import check_run_outputs, claim_run, create_exclusive
from world.nodes.process_faults import ProcessFaultScheduler
from world.nodes.processes import Child, ProcessGroup
from world.nodes.run_report import RunReport, error_line
from world.nodes.speedup import calibration_cache, choose_speedup, measure_costs
from world.nodes.steal import read_cpu_times, steal_share, steal_while_busy
from world.sim.cache import cache_dir
from world.sim.calibrate import host_probe_ms
from world.sim.resolve import resolve_scenario, start_warning
from world.sim.truth import KMeans, Truth, compute_truth

log = logging.getLogger(__name__)

ROBOT_NICENESS = 5  # robots run this much nicer than the launcher: they yield to the world, router and recorder
ROUTER_DEAD_TEARDOWN_S = 2.0  # after a router's death nothing can be told: SIGTERM at once, then SIGKILL


def check_live_port(port: int) -> int:
    """The port the live view will serve on: ``port``, refused in one line when something holds it, or for
    0 a free one chosen now (so the port said at the start is the port served)."""
    if not 0 <= port <= 65535:
        raise ConfigError("--live", "a port in 0-65535", port)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ConfigError("--live", "a port free on 127.0.0.1", Described(f"{port} ({exc.strerror})")) from None
        return s.getsockname()[1]


LIVE_START_S = 20.0


def wait_for_live(child: Child, timeout: float = LIVE_START_S) -> int:
    """The port the live view serves on, once it says so in its log; RuntimeFailure if it dies first (the
    port was taken since the check) or says nothing in ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        text = child.log_path.read_text(errors="replace") if child.log_path.exists() else ""
        found = re.search(r"live view on ws://127\.0\.0\.1:([0-9]{1,5})", text)
        if found:
            return int(found.group(1))
        if child.proc.poll() is not None or time.monotonic() > deadline:
            last = next((line for line in reversed(text.splitlines()) if line.strip()), "it said nothing")
            raise RuntimeFailure(f"the live view did not start: {last[-300:]}")
        time.sleep(0.05)


def new_run_id() -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"


def wait_for_port(endpoint: str, timeout: float) -> bool:
    """Until the router accepts connections (a readiness check, not a fixed sleep)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if endpoint.startswith("tcp/"):
            host, port = endpoint[4:].rsplit(":", 1)
            try:
                with socket.create_connection((host, int(port)), timeout=0.2):
                    return True
            except OSError:
                pass
        elif os.path.exists(endpoint.split("/", 1)[1]):
            return True
        time.sleep(0.02)  # a poll of a port that is not open yet
    return False


def check_local_robots(scenario: Scenario, local: tuple[int, ...] | None) -> tuple[int, ...]:
    """The robots this launcher starts: all by default; a subset only when the run joins a router
    (``network.connect``) that the other robots, started on other hosts, join too."""
    n = scenario.robots.count
    if local is None:
        return tuple(range(n))
    bad = [i for i in local if not 0 <= i < n]
    if bad or len(set(local)) != len(local):
        raise ConfigError("--local-robots", f"distinct robot ids in [0, {n})", list(local))
    if len(local) < n and not scenario.network.connect:
        raise ConfigError(
            "--local-robots", "every robot, unless network.connect names a router the others join", list(local)
        )
    remote = sorted({f.robot for f in scenario.faults.processes} - set(local))
    if remote:
        raise ConfigError("faults.processes", "robots this launcher starts (it signals them by pid)", remote)
    return tuple(local)


class Launcher:
    def __init__(
        self,
        scenario: Scenario,
        *,
        logs_dir: Path = Path("logs"),
        base_dir: Path | None = None,
        run_id: str | None = None,
        progress: Callable[[str], None] | None = print,
        extra_robot_args: dict[int, list[str]] | None = None,
        local_robots: tuple[int, ...] | None = None,
        live_port: int | None = None,
    ) -> None:
        scenario = checked(scenario)  # an unknown algorithm or a bad parameter: before anything starts
        if algorithm_of(scenario).needs_truth:
            raise ConfigError(
                "run.algorithm",
                "an algorithm a robot process can run (the clairvoyant baseline runs with rac compare)",
                scenario.run.algorithm,
            )
        self.local_robots = check_local_robots(scenario, local_robots)
        self.live_port = None if live_port is None else check_live_port(live_port)
        self.scenario = scenario
        self.logs_dir = logs_dir
        self.base_dir = base_dir
        self.run_id = new_run_id() if run_id is None else run_id
        self.keys = Keys(self.run_id)
        check_run_outputs(logs_dir, self.run_id)
        self.progress = progress or (lambda _line: None)
        self.extra_robot_args = extra_robot_args or {}
        self.report = RunReport(run_id=self.run_id)
        self.run_dir = logs_dir / f"{self.run_id}.d"
        self.mcap_path = logs_dir / f"{self.run_id}.mcap"
        self.group = ProcessGroup(self.run_dir)
        self.endpoint = ""
        self.truth: Truth | None = None

    # -- preparing and starting

    def prepare(self) -> Path:
        """Resolve the scenario (LP and k-means from the cache, computed on first use) into logs/<id>.toml."""
        cpu_before = read_cpu_times()  # for "auto": the host's steal while this prepares
        self.truth = compute_truth(self.scenario, base_dir=self.base_dir)
        resolved = resolve_scenario(self.scenario, self.truth)
        warning = start_warning(self.scenario, self.truth)
        if warning:
            self.progress(warning)
        if resolved.field.path and self.base_dir is not None and not Path(resolved.field.path).is_absolute():
            resolved = replace_in(resolved, **{"field.path": str((self.base_dir / resolved.field.path).resolve())})
        claim_run(self.logs_dir, self.run_id)
        path = self.logs_dir / f"{self.run_id}.toml"
        with create_exclusive(path) as handle:
            handle.write(scenario_to_toml(resolved).encode())
        if resolved.network.speedup == "auto":
            costless = replace_in(resolved, **{"truth.kmeans_budget_s": 0.0})  # a budget changes no run's cost
            cache = calibration_cache(scenario_to_toml(costless, with_docs=False), cache_dir(resolved.truth.cache_dir))
            costs, cached = measure_costs(path, cache=cache)
            probe_ms = host_probe_ms() if cached else None
            steal = steal_while_busy(cpu_before, lambda: host_probe_ms(rounds=1), read=read_cpu_times)
            speedup, why = choose_speedup(costs, probe_ms, steal=steal)
            self.progress(f"network.speedup auto: {speedup:g} ({why}; {'cached' if cached else 'measured'})")
            self.scenario = replace_in(self.scenario, **{"network.speedup": speedup})
            resolved = replace_in(resolved, **{"network.speedup": speedup})
            path.write_text(scenario_to_toml(resolved))
        self.report.speedup = float(resolved.network.speedup)
        return path

    def _common(self) -> list[str]:
        return ["--connect", self.endpoint, "--run-id", self.run_id, "--parent-pid", str(os.getpid())]

    def _env(self) -> dict[str, str]:
        return {LEASE_ENV: f"{lease_for(self.scenario.robots.count):g}"}

    def spawn_robot(self, i: int) -> None:
        child = self.group.spawn(
            f"robot{i}",
            ["-m", "agents", *self._common(), "--robot", str(i), *self.extra_robot_args.get(i, [])],
            env=self._env(),
        )
        try:  # the world, the router and the recorder go first when every robot steps at once
            os.setpriority(os.PRIO_PROCESS, child.pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + ROBOT_NICENESS))
        except OSError as exc:  # it has already exited: the monitor will say so
            log.debug("renice robot %d: %s", i, exc)

    def _start(self, scenario_file: Path) -> None:
        endpoint = self.scenario.network.connect
        if endpoint:
            check_endpoint(endpoint, what="network.connect")
        else:
            endpoint = free_loopback_endpoint()
            self.group.spawn(
                "router",
                ["-m", "world.nodes.router", "--listen", endpoint, "--parent-pid", str(os.getpid())],
                env=self._env(),
            )
            if not wait_for_port(endpoint, 20.0):
                raise RuntimeFailure(f"the router did not come up on {endpoint}")
        self.endpoint = endpoint
        self.group.spawn(
            "world",
            ["-m", "world.nodes.world_process", *self._common(), "--scenario", str(scenario_file)],
            env=self._env(),
        )
        self.group.spawn(
            "recorder", ["-m", "world.nodes.recorder", *self._common(), "--out", str(self.mcap_path)], env=self._env()
        )
        if self.live_port is not None:
            live = self.group.spawn("live", ["-m", "world.nodes.live", *self._common(), "--port", str(self.live_port)])
            self.live_port = wait_for_live(live)
            self.progress(
                f"live view on ws://127.0.0.1:{self.live_port} (Foxglove WebSocket; layout: world/foxglove/layout.json)"
            )
        for i in self.local_robots:
            self.spawn_robot(i)

    # -- the run

    def run(self) -> RunReport:
        started = time.monotonic()
        interrupted = False
        main_thread = threading.current_thread() is threading.main_thread()
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}

        def on_signal(signum, _frame):
            raise KeyboardInterrupt

        if main_thread:
            signal.signal(signal.SIGTERM, on_signal)
        transport: ZenohTransport | None = None
        monitor: RunMonitor | None = None
        faults: ProcessFaultScheduler | None = None
        watched = Watched()
        try:
            scenario_file = self.prepare()
            self.report.prepare_s = time.monotonic() - started
            self._start(scenario_file)
            transport = ZenohTransport(self.endpoint)
            faults = ProcessFaultScheduler(
                self.scenario.faults.processes,
                self.group,
                transport,
                self.keys,
                restart=self.spawn_robot,
                progress=self.progress,
            )
            assert self.truth is not None
            monitor = RunMonitor(
                self.scenario,
                self.keys,
                transport,
                self.group,
                faults,
                progress=self.progress,
                kmeans_cost=self.truth.kmeans_cost,
                launched_at=started,
                prepared=preparation_note(self.report.prepare_s, self.truth.kmeans),
            )
            n = self.scenario.robots.count
            here = "" if len(self.local_robots) == n else f" ({len(self.local_robots)} started here)"
            self.progress(
                f"run {self.run_id}: {n} robots{here} on {self.endpoint}; "
                f"logs in {self.run_dir}/, traffic to {self.mcap_path}"
            )
            vital = ("world", "recorder") if self.scenario.network.connect else ("router", "world", "recorder")
            cpu_before = read_cpu_times()
            watched = asyncio.run(monitor.watch(vital=vital))
            self.report.steal_share = steal_share(cpu_before, read_cpu_times())
            if monitor.clock_started is not None:
                self.report.startup_s = monitor.clock_started - started
        except KeyboardInterrupt:
            interrupted = True
            watched.outcome = "interrupted"
            self.progress("interrupted: stopping every process")
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, previous[signal.SIGINT])
            try:
                self._teardown(transport, faults, watched)
            except KeyboardInterrupt:  # a second Ctrl-C: no more waiting
                self.group.kill_all()
                interrupted = True
            finally:
                if transport is not None:
                    transport.close()
                if main_thread:
                    signal.signal(signal.SIGTERM, previous[signal.SIGTERM])
        self.report.wall_s = time.monotonic() - started
        self._conclude(watched, monitor, interrupted)
        return self.report

    def _teardown(
        self, transport: ZenohTransport | None, faults: ProcessFaultScheduler | None, watched: Watched
    ) -> None:
        self.group.sample()
        if faults is not None:
            faults.cancel()
            faults.wake_paused()  # a robot frozen by a pause fault must wake to hear the stop
        router_dead = watched.dead is not None and watched.dead.name == "router"
        if router_dead:  # nothing can be told any more: every process gets SIGTERM now
            self.group.stop(grace=0.0, term_wait=ROUTER_DEAD_TEARDOWN_S)
        else:
            if transport is not None and watched.final is None:  # the world sends its own stop at the end
                transport.publish(
                    self.keys.control("stop"), encode(StopMsg(reason=watched.outcome[:400])), seq=0, stamp_ns=wall_ns()
                )
            robots = [c.name for c in self.group.children if c.name.startswith("robot")]
            self.group.stop([*robots, "world"])
            self.group.stop(["recorder", "live"], grace=15.0)
            self.group.stop(["router"], grace=0.0)  # a router stops on SIGTERM
        self.report.children = self.group.exit_statuses()
        self.report.usage = {c.name: c.usage for c in self.group.children if c.usage is not None}

    def _conclude(self, watched: Watched, monitor: RunMonitor | None, interrupted: bool) -> None:
        report = self.report
        report.outcome = watched.outcome
        report.world = watched.final.summary if watched.final is not None else None
        if watched.final is not None:
            report.simulated_s = watched.final.t
        elif monitor is not None and monitor.latest is not None:
            report.simulated_s = monitor.latest.t
        report.log_path = self.mcap_path if self.mcap_path.exists() else None
        report.recorder, report.log_problem = self._check_log(watched, monitor)
        if report.log_problem is not None:
            self.progress(f"log: {report.log_problem}")
        report.failed = self._failed_robots()
        for name, said in report.failed.items():
            self.progress(f"{name} failed: {said}")
        if interrupted:
            report.exit_code = ExitStatus.INTERRUPTED
        elif report.failed:
            report.exit_code = ExitStatus.FAILED
        elif report.log_problem is None and report.outcome == "converged":
            report.exit_code = ExitStatus.OK
        elif report.log_problem is None and report.outcome == "time limit":
            report.exit_code = ExitStatus.NOT_CONVERGED
        else:
            report.exit_code = ExitStatus.FAILED

    def _failed_robots(self) -> dict[str, str]:
        """Robots whose process ended by its own error (its algorithm raised, say), with the line it said:
        the run failed, whatever the others reached. A robot the fault layer crashed was killed, not failed."""
        failed = {}
        for name, code in self.report.children.items():
            if name.startswith("robot") and code in (ExitStatus.FAILED, ExitStatus.USAGE):
                failed[name] = error_line(self.run_dir / f"{name}.log") or f"exit status {code}"
        return failed

    def _check_log(self, watched: Watched, monitor: RunMonitor | None) -> tuple[RecorderSummary | None, str | None]:
        """The recorder's summary, and why the log does not hold the whole run (None when it does)."""
        said = monitor.recorder_summary if monitor is not None else None
        if not self.mcap_path.exists():
            return said, f"no log at {self.mcap_path}"
        summary, problem = recorder_summary(self.mcap_path)
        if problem is not None or summary is None:
            failure = watched.recorder_failure or said
            covered = failure.flushed_until_ns if failure is not None else last_log_time(self.mcap_path)
            why = f"{failure.error}; " if failure is not None and failure.error else ""
            return failure, f"{why}{problem or 'no recorder summary'}; it covers {self._covers(covered, watched)}"
        if watched.final_seq is None:
            return summary, "the world never sent its final status (the run stopped before its end); the log is intact"
        seen = summary.sequences.last.get("/world/status")
        if seen != watched.final_seq or summary.sequences.gaps.get("/world/status"):
            return summary, (
                f"the log lacks the world's final status (status message {watched.final_seq}; the log's last is {seen})"
            )
        return summary, None

    def _covers(self, log_time_ns: int | None, watched: Watched) -> str:
        """How much of the run a cut log holds, in simulated time."""
        if log_time_ns is None:
            return "no message"
        if watched.start is None:
            return "only messages from before the clock started"
        t = (log_time_ns - watched.start.start_unix_ns) * watched.start.speedup / 1e9
        return f"the run up to t = {max(0.0, t):.2f} s"


def preparation_note(prepare_s: float, kmeans: KMeans) -> str:
    """For the startup line: how long resolving the scenario took, k-means' part when it ran here, and
    whether the k-means reference is a budget's cut (from the cache too)."""
    parts = [f"{prepare_s:.1f} s of it resolving the scenario"] if prepare_s >= 1.0 else []
    if kmeans.seconds > 0:
        ran = kmeans.restarts - kmeans.resumed_from
        after = f", after the {kmeans.resumed_from} cached" if kmeans.resumed_from else ""
        parts.append(f"weighted k-means: {ran} restarts in {kmeans.seconds:.1f} s{after}")
    if kmeans.restarts < kmeans.asked:
        parts.append(
            f"the k-means reference is the best of {kmeans.restarts} of {kmeans.asked} restarts: "
            "truth.kmeans_budget_s cut them, and 0 finishes them"
        )
    return f" ({'; '.join(parts)})" if parts else ""
