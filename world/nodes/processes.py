"""The OS processes of a run: started by the launcher, watched by liveness, ended by pid.

Children run in their own sessions (a terminal's Ctrl-C reaches only the launcher, which ends them in
order) with one BLAS thread each; their output goes to ``<run>.d/<name>.log`` and their pids to
``<run>.d/processes.json``. Every process is reaped, whatever happened.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from protocol.lifecycle import child_env

log = logging.getLogger(__name__)


@dataclass
class Usage:
    """A process's CPU time (user + system) and memory, from its latest sample."""

    cpu_s: float
    rss_mb: float
    peak_rss_mb: float


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    usage: Usage | None = None
    _handle: psutil.Process | None = field(default=None, repr=False)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def sample(self) -> None:
        """Take a CPU and memory sample, while it runs (the last one stays once it has gone)."""
        try:
            if self._handle is None:
                self._handle = psutil.Process(self.pid)
            with self._handle.oneshot():
                cpu = self._handle.cpu_times()
                rss = self._handle.memory_info().rss / 2**20
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            return
        peak = max(rss, self.usage.peak_rss_mb if self.usage else 0.0)
        self.usage = Usage(cpu_s=cpu.user + cpu.system, rss_mb=rss, peak_rss_mb=peak)

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class ProcessGroup:
    """The children of one run, by name (a restarted robot replaces its entry; all are reaped)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.children: list[Child] = []

    def spawn(
        self, name: str, args: list[str], *, netns: str | None = None, env: dict[str, str] | None = None
    ) -> Child:
        """``python args...`` as a child named ``name`` (inside network namespace ``netns`` when given: ``ip
        netns exec`` execs Python, so the pid stays the child's own), with ``env`` added to its environment."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / f"{name}.log"
        handle = path.open("ab")
        prefix = ["ip", "netns", "exec", netns] if netns else []
        try:
            proc = subprocess.Popen(
                [*prefix, sys.executable, *args],
                stdout=handle,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**child_env(), **(env or {})},
                start_new_session=True,
            )
        finally:
            handle.close()
        child = Child(name=name, proc=proc, log_path=path)
        self.children.append(child)
        pids = {c.name: c.pid for c in self.children}
        (self.run_dir / "processes.json").write_text(json.dumps({"launcher": os.getpid(), **pids}))
        return child

    def latest(self, name: str) -> Child | None:
        """The newest child of that name (a restarted robot's)."""
        return next((c for c in reversed(self.children) if c.name == name), None)

    def dead(self, names: tuple[str, ...]) -> list[Child]:
        """The newest child of each of ``names`` that has exited."""
        out = []
        for name in names:
            child = self.latest(name)
            if child is not None and not child.alive():
                out.append(child)
        return out

    def sample(self) -> None:
        for c in self.children:
            if c.alive():
                c.sample()

    def signal(self, name: str, sig: signal.Signals) -> Child | None:
        """Send ``sig`` to the newest live child of that name, by pid."""
        child = self.latest(name)
        if child is None or not child.alive():
            return None
        try:
            os.kill(child.pid, sig)
        except ProcessLookupError:
            return None
        return child

    def stop(self, names: list[str] | None = None, *, grace: float = 8.0, term_wait: float = 5.0) -> None:
        """Wait up to ``grace`` for the children to exit on their own, then SIGTERM, then SIGKILL; by pid,
        always reaped."""
        targets = [c for c in self.children if names is None or c.name in names]
        deadline = time.monotonic() + grace
        for c in targets:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for sig, wait in ((signal.SIGTERM, term_wait), (signal.SIGKILL, 5.0)):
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
            until = time.monotonic() + wait
            for c in living:
                try:
                    c.proc.wait(timeout=max(0.0, until - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass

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
                log.error("%s (pid %d) survived SIGKILL for 10 s", c.name, c.pid)

    def exit_statuses(self) -> dict[str, int | None]:
        return {c.name: c.returncode for c in self.children}
