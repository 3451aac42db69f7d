"""A run spread over several hosts: one Zenoh router per host, linked router to router, robots on every
host, the world and the recorder (``rac run --robots``) on host 0.

The hosts are network namespaces (``world.experiments.hosts``) for the tests and the netem study; the
commands started here are the ones docs/deployment.md gives a user for real hosts. Host 0's router
listens for the other routers on its named address (``--link-listen``); every other router links to it
(``--link-connect``), so traffic between robots on hosts 1 and 2 goes through host 0's router. Every
process is started through ``spawn`` (the caller's own bookkeeping, which reaps by pid).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from world.experiments.hosts import Hosts

ROUTER_PORT = 7447  # each host's router for its own clients, on that host's loopback
LINK_PORT = 7448  # host 0's router for the other routers, on host 0's address
LOCAL = f"tcp/127.0.0.1:{ROUTER_PORT}"

# (name, python arguments, network namespace, extra environment) -> the started process
Spawn = Callable[[str, list[str], str, dict[str, str]], subprocess.Popen]


def spread(n: int, hosts: int) -> list[tuple[int, ...]]:
    """Robots 0..n-1 in contiguous blocks over the hosts, as even as can be (host 0 gets the first)."""
    out, start = [], 0
    for k in range(hosts):
        size = n // hosts + (1 if k < n % hosts else 0)
        out.append(tuple(range(start, start + size)))
        start += size
    return out


def wait_for_output(proc: subprocess.Popen, log: Path, text: str, timeout: float) -> None:
    """Until ``text`` appears in a process's log (a readiness check, like waiting for a port); fails at once,
    with the log's end, when the process exits first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        seen = log.read_text(errors="replace") if log.exists() else ""
        if text in seen:
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{log.stem} exited with {proc.returncode} before saying {text!r}:\n{seen[-3000:]}")
        time.sleep(0.05)  # a poll of a file not written yet
    raise TimeoutError(f"{text!r} not in {log} within {timeout} s")


@dataclass
class MultiHost:
    """The routers and processes of runs over ``hosts``. ``router_extra[k]`` is host k's router
    configuration file (TLS, user/password), ``client_env`` the environment every client gets (e.g.
    ``RAC_ZENOH_CLIENT_EXTRA``); ``link`` is the protocol of the router links (tcp, tls, udp)."""

    hosts: Hosts
    spawn: Spawn
    log_dir: Path
    link: str = "tcp"
    router_extra: tuple[Path, ...] = ()
    client_env: dict[str, str] | None = None

    @property
    def link_endpoint(self) -> str:
        return f"{self.link}/{self.hosts.address(0)}:{LINK_PORT}"

    def router_args(
        self, k: int, *, listen: str = LOCAL, extra: Path | None = None, link_timeout: float = 20.0
    ) -> list[str]:
        args = ["-m", "world.nodes.router", "--listen", listen]
        args += (
            ["--link-listen", self.link_endpoint]
            if k == 0
            else ["--link-connect", self.link_endpoint, "--link-timeout", str(link_timeout)]
        )
        extra = extra or (self.router_extra[k] if self.router_extra else None)
        return args + (["--extra", str(extra)] if extra else [])

    def start_routers(self, *, timeout: float = 30.0) -> list[subprocess.Popen]:
        """Host 0's router, then every other host's, each linked to host 0's; returns once all are up."""
        procs = []
        for k, ns in enumerate(self.hosts.names):
            proc = self.spawn(f"router{k}", self.router_args(k), ns, {})
            wait_for_output(proc, self.log_dir / f"router{k}.log", "router listening", timeout)
            procs.append(proc)
        return procs

    def start_run(
        self, run_id: str, overrides: list[str], *, logs: Path, blocks: list[tuple[int, ...]]
    ) -> subprocess.Popen:
        """The launcher on host 0 (world, recorder and its own block of robots) and the other hosts' robots;
        returns the launcher, whose exit ends the run (every robot stops on its stop message)."""
        env = self.client_env or {}
        args = [
            "-m",
            "world.cli",
            "run",
            "--logs",
            str(logs),
            "--run-id",
            run_id,
            "--local-robots",
            ",".join(map(str, blocks[0])),
        ]
        for o in [*overrides, f"network.connect='{LOCAL}'"]:
            args += ["-s", o]
        launcher = self.spawn(f"{run_id}-launcher", args, self.hosts.names[0], env)
        for k, block in enumerate(blocks[1:], start=1):
            for i in block:
                self.spawn(
                    f"{run_id}-robot{i}",
                    ["-m", "agents", "--connect", LOCAL, "--run-id", run_id, "--robot", str(i)],
                    self.hosts.names[k],
                    env,
                )
        return launcher
