"""Helpers for tests that spawn real processes: every process is tracked and reaped by pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from protocol.keys import Keys
from protocol.transport import Envelope
from protocol.zenoh_transport import ZenohTransport, free_loopback_endpoint
from world.nodes.launcher import child_env, wait_for_port


class Spawned:
    """Processes a test started; ``reap`` kills (by pid) and waits for every one still running."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], *, log: Path) -> subprocess.Popen:
        handle = log.open("wb")
        try:
            proc = subprocess.Popen([sys.executable, *args], stdout=handle, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True)
        finally:
            handle.close()
        self.procs.append(proc)
        return proc

    def reap(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


@contextmanager
def router(spawned: Spawned, tmp_path: Path) -> Iterator[str]:
    endpoint = free_loopback_endpoint()
    spawned.start(["-m", "world.nodes.router", "--listen", endpoint], log=tmp_path / "router.log")
    assert wait_for_port(endpoint, 20.0), "the router did not come up"
    yield endpoint


class Watcher:
    """A test's own Zenoh client on a run: keeps the latest message per key, and lets a test wait for one."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.keys = Keys(run_id)
        self.transport = ZenohTransport(endpoint)
        self.latest: dict[str, dict] = {}
        self.changed = threading.Condition()
        self.handle = self.transport.subscribe(self.keys.everything, self._on)

    def _on(self, env: Envelope) -> None:
        try:
            obj = json.loads(env.payload)
        except ValueError:
            return
        with self.changed:
            self.latest[env.key] = obj
            self.changed.notify_all()

    def wait_for(self, key: str, test, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        with self.changed:
            while True:
                obj = self.latest.get(key)
                if obj is not None and test(obj):
                    return obj
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no message on {key} satisfied the condition within {timeout} s "
                                       f"(latest: {str(obj)[:200]})")
                self.changed.wait(remaining)

    def close(self) -> None:
        self.handle.close()
        self.transport.close()


def pids_of(run_dir: Path) -> dict[str, int]:
    return json.loads((run_dir / "processes.json").read_text())


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie still answers kill 0: look at its state
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False
