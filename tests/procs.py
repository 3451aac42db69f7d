"""Helpers for tests that spawn real processes: every process is tracked and reaped by pid, and a test's
own Zenoh client waits for messages in the order they came."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from protocol.errors import WireError
from protocol.keys import Keys, decode_topic
from protocol.lifecycle import child_env
from protocol.transport import Envelope
from protocol.wire import Limits
from protocol.zenoh_transport import ZenohTransport, free_loopback_endpoint
from world.nodes.launcher import wait_for_port


class Spawned:
    """Processes a test started; ``reap`` kills (by pid) and waits for every one still running."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(
        self,
        args: list[str],
        *,
        log: Path,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
        netns: str | None = None,
    ) -> subprocess.Popen:
        """``python args...``; inside network namespace ``netns`` when given (``ip netns exec`` execs the
        command, so the pid is the Python process's own)."""
        handle = log.open("wb")
        prefix = ["ip", "netns", "exec", netns] if netns else []
        try:
            proc = subprocess.Popen(
                [*prefix, sys.executable, *args],
                stdout=handle,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**child_env(), **(env or {})},
                start_new_session=True,
                cwd=cwd,
            )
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
    """A test's own Zenoh client on a run. Every message of the run, decoded with its topic's record, goes
    to a queue per key in arrival order; ``wait_for`` takes them in order until one satisfies a condition.
    A payload that does not decode (an attack the test itself sent) is kept as ``None``."""

    def __init__(self, endpoint: str, run_id: str, limits: Limits | None = None) -> None:
        self.keys = Keys(run_id)
        self.limits = limits or Limits(n=10_000, m=-1)
        self.transport = ZenohTransport(endpoint)
        self.queues: dict[str, deque[Any]] = defaultdict(deque)
        self.changed = threading.Condition()
        self.handle = self.transport.subscribe(self.keys.everything, self._on)

    def _on(self, env: Envelope) -> None:
        topic = self.keys.topic(env.key)
        try:
            record = decode_topic(topic, env.payload, self.limits) if topic is not None else None
        except WireError:
            record = None
        with self.changed:
            self.queues[env.key].append(record)
            self.changed.notify_all()

    def wait_for(self, key: str, test: Callable[[Any], bool], timeout: float) -> Any:
        """The first message on ``key`` from now on (in arrival order) that is a record and passes ``test``."""
        deadline = time.monotonic() + timeout
        skipped: list[str] = []
        with self.changed:
            while True:
                queue = self.queues[key]
                while queue:
                    record = queue.popleft()
                    if record is not None and test(record):
                        return record
                    skipped.append(str(record)[:120])
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"no message on {key} satisfied the condition within {timeout} s "
                        f"(passed over {len(skipped)}: {skipped[-3:]})"
                    )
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
