"""``rac run``: a Zenoh router, the world, the recorder and one process per robot, for one run.

The launcher starts every process, lets the world hold the liveliness barrier and start the clock,
shows progress from the world's ground-truth messages, and ends every process it started, by pid,
when the run ends, when a process fails, or on Ctrl-C / SIGTERM: first with a stop message, then
SIGTERM, then SIGKILL. Children run in their own sessions (a terminal's Ctrl-C reaches only the
launcher, which shuts them down in order, recorder last) and stop by themselves if the launcher dies.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from protocol.config import Scenario, replace_in, scenario_to_toml
from protocol.errors import RuntimeFailure
from protocol.keys import Keys
from protocol.transport import AsyncInbox, Envelope
from protocol.zenoh_transport import ZenohTransport, check_endpoint, free_loopback_endpoint
from world.sim.resolve import resolve_scenario
from world.sim.truth import compute_truth

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_NOT_CONVERGED, EXIT_INTERRUPTED = 0, 1, 3, 130
MODE_LETTERS = "PEC"


def new_run_id() -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def wait_for_port(endpoint: str, timeout: float) -> bool:
    """Until the router accepts TCP connections (a readiness check, not a fixed sleep)."""
    if not endpoint.startswith("tcp/"):
        path = endpoint.split("/", 1)[1]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if os.path.exists(path):
                return True
            time.sleep(0.02)
        return False
    host, port = endpoint[4:].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.02)
    return False


_TICK = os.sysconf("SC_CLK_TCK")


@dataclass
class ProcessSample:
    cpu_s: float  # user + system
    rss_mb: float
    peak_rss_mb: float


def sample_process(pid: int) -> ProcessSample | None:
    """CPU time and resident memory of a live process from /proc (None once it has gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after the command name, which may hold spaces
    cpu = (int(fields[11]) + int(fields[12])) / _TICK
    mem = {line.split(":")[0]: line.split()[1] for line in status.splitlines() if line.startswith(("VmRSS", "VmHWM"))}
    return ProcessSample(cpu_s=cpu, rss_mb=int(mem.get("VmRSS", 0)) / 1024, peak_rss_mb=int(mem.get("VmHWM", 0)) / 1024)


@dataclass
class RunReport:
    run_id: str
    outcome: str = "not started"
    exit_code: int = EXIT_FAILED
    log_path: Path | None = None
    world: dict = field(default_factory=dict)
    recorder: dict = field(default_factory=dict)
    wall_s: float = 0.0
    prepare_s: float = 0.0  # of wall_s: resolving the scenario (the LP and k-means, computed on first use)
    children: dict[str, int] = field(default_factory=dict)  # name -> exit status
    usage: dict[str, ProcessSample] = field(default_factory=dict)  # name -> last sample before it ended


class Launcher:
    def __init__(self, scenario: Scenario, *, logs_dir: Path = Path("logs"), base_dir: Path | None = None,
                 run_id: str | None = None, progress: Callable[[str], None] | None = print,
                 extra_robot_args: dict[int, list[str]] | None = None) -> None:
        if scenario.run.algorithm == "clairvoyant":
            from protocol.errors import ConfigError
            raise ConfigError("run.algorithm", "robust or standard for multi-process runs "
                              "(the clairvoyant baseline runs with rac compare)", "clairvoyant")
        self.scenario = scenario
        self.logs_dir = logs_dir
        self.base_dir = base_dir
        self.run_id = run_id or new_run_id()
        self.keys = Keys(self.run_id)
        self.progress = progress or (lambda _line: None)
        self.children: list[Child] = []
        self.extra_robot_args = extra_robot_args or {}
        self.report = RunReport(run_id=self.run_id)
        self._world_ended = False
        self._paused: set[str] = set()
        self.run_dir = logs_dir / f"{self.run_id}.d"
        self.mcap_path = logs_dir / f"{self.run_id}.mcap"

    # -- processes

    def spawn(self, name: str, args: list[str]) -> Child:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / f"{name}.log"
        handle = path.open("wb")
        try:
            proc = subprocess.Popen([sys.executable, *args], stdout=handle, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True)
        finally:
            handle.close()
        child = Child(name=name, proc=proc, log_path=path)
        self.children.append(child)
        pids = {c.name: c.pid for c in self.children}
        (self.run_dir / "processes.json").write_text(json.dumps({"launcher": os.getpid(), **pids}))
        return child

    def stop_children(self, names: list[str] | None = None, *, grace: float = 8.0) -> None:
        """Wait for children to exit on their own, then SIGTERM, then SIGKILL; by pid, always reaped."""
        targets = [c for c in self.children if names is None or c.name in names]
        deadline = time.monotonic() + grace
        for c in targets:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            living = [c for c in targets if c.alive()]
            if not living:
                break
            for c in living:
                if grace > 0:
                    log.warning("%s (pid %d) did not stop; sending %s", c.name, c.pid, sig.name)
                try:
                    os.kill(c.pid, sig)
                except ProcessLookupError:
                    pass
            for c in living:
                try:
                    c.proc.wait(timeout=wait)
                except subprocess.TimeoutExpired:
                    pass
        for c in targets:
            self.report.children[c.name] = c.proc.poll()

    def kill_all(self) -> None:
        for c in self.children:
            if c.alive():
                try:
                    os.kill(c.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            try:
                c.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass

    # -- the run

    def prepare(self) -> Path:
        """Resolve the scenario (LP and k-means from the cache, computed on first use) into logs/<id>.toml."""
        truth = compute_truth(self.scenario, base_dir=self.base_dir)
        self.truth = truth
        resolved = resolve_scenario(self.scenario, truth)
        if resolved.field.path and self.base_dir is not None and not Path(resolved.field.path).is_absolute():
            resolved = replace_in(resolved, **{"field.path": str((self.base_dir / resolved.field.path).resolve())})
        self.resolved = resolved
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        path = self.logs_dir / f"{self.run_id}.toml"
        path.write_text(scenario_to_toml(resolved))
        return path

    def run(self) -> RunReport:
        started = time.monotonic()
        interrupted = False
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum, _frame):
            raise KeyboardInterrupt

        main_thread = threading.current_thread() is threading.main_thread()
        if main_thread:
            signal.signal(signal.SIGTERM, on_signal)
        transport: ZenohTransport | None = None
        try:
            scenario_file = self.prepare()
            self.report.prepare_s = time.monotonic() - started
            endpoint = self.scenario.network.connect
            if endpoint:
                check_endpoint(endpoint, what="network.connect")
            else:
                endpoint = free_loopback_endpoint()
                self.spawn("router", ["-m", "world.nodes.router", "--listen", endpoint, "--parent-pid", str(os.getpid())])
                if not wait_for_port(endpoint, 20.0):
                    raise RuntimeFailure(f"the router did not come up on {endpoint}")
            transport = ZenohTransport(endpoint)
            self.endpoint = endpoint
            common = ["--connect", endpoint, "--run-id", self.run_id, "--parent-pid", str(os.getpid())]
            self.spawn("world", ["-m", "world.nodes.world_process", *common, "--scenario", str(scenario_file)])
            self.spawn("recorder", ["-m", "world.nodes.recorder", *common, "--out", str(self.mcap_path)])
            for i in range(self.scenario.robots.count):
                self.spawn(f"robot{i}", ["-m", "agents", *common, "--robot", str(i),
                                         *self.extra_robot_args.get(i, [])])
            self.progress(f"run {self.run_id}: {self.scenario.robots.count} robots on {endpoint}; "
                          f"logs in {self.run_dir}/, traffic to {self.mcap_path}")
            asyncio.run(self._monitor(transport))
        except KeyboardInterrupt:
            interrupted = True
            self.report.outcome = "interrupted"
            self.progress("interrupted: stopping every process")
        finally:
            if main_thread:
                signal.signal(signal.SIGINT, previous[signal.SIGINT])
            self._sample_usage()
            for name in self._paused:  # a robot frozen by a pause fault must wake to hear the stop
                child = next((c for c in reversed(self.children) if c.name == name), None)
                if child is not None and child.alive():
                    os.kill(child.pid, signal.SIGCONT)
            try:
                if transport is not None and not self._world_ended:  # the world sends its own stop at the end
                    transport.publish(self.keys.control("stop"), json.dumps({"reason": self.report.outcome}).encode(),
                                      seq=0, stamp_ns=time.time_ns())
                order = [c.name for c in self.children if c.name.startswith("robot")]
                self.stop_children([*order, "world"])
                self.stop_children(["recorder"], grace=15.0)
                self.stop_children(["router"], grace=0.0)  # a router stops on SIGTERM
            except KeyboardInterrupt:  # a second Ctrl-C: no more waiting
                self.kill_all()
                interrupted = True
            finally:
                if transport is not None:
                    transport.close()
                if main_thread:
                    signal.signal(signal.SIGTERM, previous[signal.SIGTERM])
        self.report.wall_s = time.monotonic() - started
        self.report.recorder = self._last_json("recorder")
        self.report.log_path = self.mcap_path if self.mcap_path.exists() else None
        if interrupted:
            self.report.exit_code = EXIT_INTERRUPTED
        elif self.report.outcome == "converged":
            self.report.exit_code = EXIT_OK
        elif self.report.outcome == "time limit":
            self.report.exit_code = EXIT_NOT_CONVERGED
        else:
            self.report.exit_code = EXIT_FAILED
        return self.report

    def _last_json(self, name: str) -> dict:
        for c in self.children:
            if c.name == name:
                for line in reversed(c.tail(50).splitlines()):
                    if line.startswith("{"):
                        try:
                            return json.loads(line)
                        except ValueError:
                            return {}
        return {}

    async def _monitor(self, transport: ZenohTransport) -> None:
        inbox = AsyncInbox()
        handles = [transport.subscribe(self.keys.world("status"), inbox.deliver),
                   transport.subscribe(self.keys.world("truth"), inbox.deliver),
                   transport.subscribe(self.keys.world("log"), inbox.deliver),
                   transport.subscribe(self.keys.control("start"), inbox.deliver)]
        s = self.scenario
        limit = s.network.startup_timeout + s.run.duration / s.network.speedup + 60.0
        last_print = 0.0
        last_usage = 0.0
        latest: dict | None = None
        try:
            async with asyncio.timeout(limit):
                while True:
                    try:
                        async with asyncio.timeout(0.5):
                            env = await inbox.get()
                    except TimeoutError:
                        env = None
                    if time.monotonic() - last_usage >= 1.0:
                        last_usage = time.monotonic()
                        self._sample_usage()
                    if env is None:  # quiet for half a second: has a process we depend on died?
                        failed = [c for c in self.children
                                  if not c.alive() and c.name in ("world", "recorder", "router")]
                        if failed:
                            c = failed[0]
                            self.report.outcome = f"{c.name} exited with status {c.proc.returncode}"
                            self.progress(f"{c.name} (pid {c.pid}) exited early; its log ends:\n{c.tail()}")
                            return
                        continue
                    if not isinstance(env, Envelope):
                        continue
                    try:
                        obj = json.loads(env.payload)
                    except ValueError:
                        continue
                    if env.key == self.keys.control("start"):
                        self._schedule_process_faults(transport, obj)
                    elif env.key == self.keys.world("truth"):
                        latest = obj
                        if time.monotonic() - last_print >= 1.0:
                            last_print = time.monotonic()
                            self.progress(self._line(obj))
                    elif env.key == self.keys.world("log"):
                        if obj.get("level", 0) >= 3:
                            self.progress(f"world: {obj.get('message')}")
                    elif obj.get("status") == "running":
                        self.progress("all processes connected; the clock has started")
                    elif obj.get("status") in ("done", "failed"):
                        self._world_ended = True
                        self.report.outcome = obj.get("reason", obj["status"])
                        self.report.world = obj.get("summary", {})
                        if latest is not None:
                            self.progress(self._line(latest))
                        return
        except TimeoutError:
            self.report.outcome = f"no end after {limit:.0f} s wall"
        finally:
            for h in handles:
                h.close()

    def _schedule_process_faults(self, transport: ZenohTransport, start: dict) -> None:
        """Pauses and crashes of robot processes at their true times (scenario faults.processes)."""
        faults = self.scenario.faults.processes
        if not faults or getattr(self, "_faults_scheduled", False):
            return
        self._faults_scheduled = True
        loop = asyncio.get_running_loop()
        start_ns, speedup = int(start["start_unix_ns"]), float(start["speedup"])
        seq = iter(range(10**9))

        def at(true_s: float, action: Callable[[], None]) -> None:
            delay = max(0.0, (start_ns + true_s / speedup * 1e9 - time.time_ns()) / 1e9)
            loop.call_later(delay, action)

        def act(kind: str, robot: int, sig: signal.Signals | None, true_s: float) -> None:
            child = next((c for c in reversed(self.children) if c.name == f"robot{robot}"), None)
            if kind == "restart":
                child = self.spawn(f"robot{robot}", ["-m", "agents", "--connect", self.endpoint, "--run-id",
                                                     self.run_id, "--parent-pid", str(os.getpid()), "--robot",
                                                     str(robot), *self.extra_robot_args.get(robot, [])])
            elif child is not None and child.alive() and sig is not None:
                os.kill(child.pid, sig)
                (self._paused.add if kind == "pause" else self._paused.discard)(child.name)
            record = {"kind": kind, "robot": robot, "t": true_s, "pid": child.pid if child else None}
            transport.publish(f"{self.keys.prefix}/faults/processes", json.dumps(record).encode(), seq=next(seq),
                              stamp_ns=time.time_ns())
            self.progress(f"fault: {kind} robot {robot} at t = {true_s:.2f} s")

        for f in faults:
            if f.kind == "pause":
                at(f.at, lambda f=f: act("pause", f.robot, signal.SIGSTOP, f.at))
                at(f.at + f.duration, lambda f=f: act("resume", f.robot, signal.SIGCONT, f.at + f.duration))
            else:
                at(f.at, lambda f=f: act("crash", f.robot, signal.SIGKILL, f.at))
                if f.duration > 0:
                    at(f.at + f.duration, lambda f=f: act("restart", f.robot, None, f.at + f.duration))

    def _sample_usage(self) -> None:
        for c in self.children:
            sample = sample_process(c.pid) if c.alive() else None
            if sample is not None:
                self.report.usage[c.name] = sample

    def _line(self, truth: dict) -> str:
        modes = truth.get("modes", [])
        counts = " ".join(f"{MODE_LETTERS[m]}:{sum(1 for x in modes if x == m)}" for m in range(3))
        kcost = getattr(self, "truth", None) and self.truth.kmeans_cost
        cost = truth.get("cost")
        ratio = f" ({cost / kcost:.3f}x k-means)" if cost and kcost and math.isfinite(kcost) else ""
        l2 = [e for e in truth.get("errors", {}).get("l2", []) if e is not None]
        l2_text = f"  L2 {sum(l2) / len(l2):.4f}" if l2 else ""
        spread = truth.get("consensus")
        spread_text = f"  spread {spread:.4f}" if spread is not None else ""
        alive = sum(1 for a in truth.get("alive", []) if a)
        return (f"t={truth.get('t', 0):6.2f}s  {counts}  alive {alive}  H={cost:.4e}{ratio}{l2_text}{spread_text}"
                f"  missed ticks {truth.get('missed_ticks', 0)}")


def print_report(report: RunReport, out=sys.stdout) -> None:
    w = report.world
    prepared = (f" (of which {report.prepare_s:.1f} s resolving the scenario: the LP and k-means on first use)"
                if report.prepare_s >= 1.0 else "")
    print(f"\nrun {report.run_id}: {report.outcome} after {w.get('t', float('nan')):.2f} simulated s, "
          f"{report.wall_s:.1f} s wall{prepared}", file=out)
    for key, label in (("cost_ratio", "cost / k-means optimum"), ("l2", "L2(phi_hat - phi)"),
                       ("max_centroid_error", "max |p_i - C_hat_i|"), ("consensus", "consensus spread"),
                       ("missed_ticks", "world ticks missed"), ("alive", "robots alive at the end")):
        if w.get(key) is not None:
            value = w[key]
            print(f"  {label:<24} {value:.4f}" if isinstance(value, float) else f"  {label:<24} {value}", file=out)
    robots = [u for name, u in report.usage.items() if name.startswith("robot")]
    if robots and report.wall_s > 0:
        cpu = sum(u.cpu_s for u in robots) / len(robots)
        peak = max(u.peak_rss_mb for u in robots)
        print(f"  {'per robot process':<24} {cpu:.1f} CPU s on average, peak RSS {peak:.0f} MB", file=out)
    r = report.recorder
    if r:
        print(f"  {'recorded':<24} {r.get('messages')} messages, {r.get('total_gaps')} sequence gaps, "
              f"{r.get('rejected')} rejected", file=out)
    if report.log_path is not None:
        print(f"  log: {report.log_path}", file=out)
