"""Test hosts as Linux network namespaces: ``count`` hosts, each with its own network stack (loopback and
one veth interface), joined by a bridge in a hub namespace. Made by the test, always removed.

Every host gets a private address ``10.212.0.<k+1>/24`` that exists only inside these namespaces (each
set of namespaces is its own isolated network, so parallel runs may reuse it). Needs root and ``ip``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from itertools import count as counter

SUBNET = "10.212.0"
_made = counter()


def cannot_make_hosts() -> str | None:
    """Why network-namespace hosts cannot be made here (None when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    return None


def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


class Hosts:
    """``with Hosts(3) as hosts``: hosts.names[k] is host k's namespace, hosts.address(k) its address."""

    def __init__(self, count: int) -> None:
        tag = f"rac{os.getpid()}x{next(_made)}"
        self.names = [f"{tag}h{k}" for k in range(count)]
        self.hub = f"{tag}hub"
        self._made: list[str] = []

    def address(self, k: int) -> str:
        return f"{SUBNET}.{k + 1}"

    def __enter__(self) -> Hosts:
        try:
            self._add(self.hub)
            _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.hub, "link", "set", "br0", "up")
            for k, name in enumerate(self.names):
                self._add(name)
                _ip("link", "add", "eth0", "netns", name, "type", "veth", "peer", "name", f"v{k}", "netns", self.hub)
                _ip("-n", name, "addr", "add", f"{self.address(k)}/24", "dev", "eth0")
                _ip("-n", name, "link", "set", "lo", "up")
                _ip("-n", name, "link", "set", "eth0", "up")
                _ip("-n", self.hub, "link", "set", f"v{k}", "master", "br0")
                _ip("-n", self.hub, "link", "set", f"v{k}", "up")
        except BaseException:
            self.remove()
            raise
        return self

    def _add(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def netem(self, k: int, spec: list[str]) -> None:
        """``tc netem`` on host k's outgoing link, e.g. ["loss", "10%", "delay", "5ms"]."""
        proc = subprocess.run(
            ["ip", "netns", "exec", self.names[k], "tc", "qdisc", "replace", "dev", "eth0", "root", "netem", *spec],
            capture_output=True,
            text=True,
            timeout=30,
        )
        if proc.returncode != 0:
            raise OSError(f"tc netem {' '.join(spec)} on {self.names[k]}: {proc.stderr.strip()}")

    def remove(self) -> None:
        """Delete every namespace made (their veth pairs go with them). Processes must be reaped first."""
        while self._made:
            name = self._made.pop()
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)

    def __exit__(self, *exc: object) -> None:
        self.remove()
