"""Robots on three hosts for real: network namespaces as hosts, one Zenoh router per host linked router to
router over mutual TLS with user/password authentication, 10 robot processes spread over the hosts, the
world and the recorder on host 0. The run converges with the cost of the one-host run (the lockstep
runner, which tests/world/nodes/test_processes.py ties to one-host processes); a router with a certificate
from another CA, and one with a wrong password, are each refused with the reason.

Skipped, with the reason, where namespaces cannot be made (not root, no ``ip``). The namespaces are
always removed, after every process in them has been reaped by pid.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from certs import Authority, tls_extra
from conftest import SMALL
from procs import Spawned, alive

from protocol.config import load_scenario
from world.analysis.runlog import read_run
from world.experiments.hosts import Hosts, cannot_make_hosts
from world.experiments.multihost import LOCAL, MultiHost, spread
from world.sim.lockstep import run_lockstep, summary
from world.sim.truth import compute_truth

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(cannot_make_hosts() is not None, reason=str(cannot_make_hosts())),
]

# SMALL with 10 robots, its dead zone off and a stronger consensus gain: with the dead zone, SMALL's
# coarse basis leaves a wide band in which each run's estimate settles wherever its path took it (two
# one-host process runs measured 1.273 and 1.240 of the k-means optimum); without it every run descends
# to the optimum (lockstep: 1.0005 of it at 25.7 s). Convergence is asked for at a consensus spread of
# 0.01 (not 0.005, which needs over 40 s here). At real time: at speed-up 2 on this loaded 2-core machine
# the cost ratio measured 1.006, 1.015 and once beyond 2%; at 1, 1.0004 with a load average of 11.
MULTIHOST = [
    *SMALL,
    "robots.count=10",
    "network.speedup=1",
    "estimator.dead_zone=off",
    "estimator.zeta=15",
    "run.convergence.consensus_tol=0.01",
]
USER, PASSWORD = "lab", "c0verage"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Three linked hosts with TLS and passwords: (MultiHost, its Spawned, the PKI folder, the other CA)."""
    tmp = tmp_path_factory.mktemp("multihost")
    spawned = Spawned()
    hosts = Hosts(3)
    try:
        hosts.__enter__()
    except OSError as exc:
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        ca, other = Authority(tmp, "lab"), Authority(tmp, "other")
        users = tmp / "users.txt"
        users.write_text(f"{USER}:{PASSWORD}\n")
        extras = []
        for k in range(3):
            cert, key = ca.issue(f"host{k}", [hosts.address(k)])
            path = tmp / f"router{k}.json"
            path.write_text(json.dumps(tls_extra(ca.path, cert, key, user=USER, password=PASSWORD, users=users)))
            extras.append(path)
        client = tmp / "client.json"
        client.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": USER, "password": PASSWORD}}}}))
        spawn = lambda name, args, ns, env: spawned.start(args, log=tmp / f"{name}.log", env=env, netns=ns)  # noqa: E731
        mh = MultiHost(
            hosts,
            spawn,
            tmp,
            link="tls",
            router_extra=tuple(extras),
            client_env={"RAC_ZENOH_CLIENT_EXTRA": str(client)},
        )
        mh.start_routers()
        yield mh, spawned, tmp, ca, other, users
    finally:
        spawned.reap()
        hosts.remove()


def _refused(lab, name: str, extra: dict) -> str:
    mh, spawned, tmp, *_ = lab
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(extra))
    args = mh.router_args(2, listen="tcp/127.0.0.1:7449", extra=path, link_timeout=2.0)
    proc = spawned.start(args, log=tmp / f"{name}.log", netns=mh.hosts.names[2])
    assert proc.wait(timeout=60) == 1
    return (tmp / f"{name}.log").read_text()


def test_a_router_with_a_certificate_from_another_ca_is_refused(lab):
    mh, _, _, ca, other, users = lab
    cert, key = other.issue("intruder", [mh.hosts.address(2)])
    out = _refused(lab, "wrong-cert", tls_extra(ca.path, cert, key, user=USER, password=PASSWORD, users=users))
    assert f"rac router: error: no link to the router at {mh.link_endpoint} within 2 s: " in out
    assert f"{mh.link_endpoint} refused this router's certificate" in out
    assert "connect_certificate must be signed by a CA that router trusts" in out


def test_a_router_with_a_wrong_password_is_refused(lab):
    mh, _, _, ca, _, users = lab
    cert, key = ca.issue("guesser", [mh.hosts.address(2)])
    out = _refused(lab, "wrong-password", tls_extra(ca.path, cert, key, user=USER, password="guess", users=users))
    assert (
        f"{mh.link_endpoint} accepted the TLS handshake and this router's certificate but refused the Zenoh "
        "session: wrong user or password (transport.auth.usrpwd)" in out
    )


def test_ten_robots_on_three_hosts_converge_with_the_one_host_cost(lab):
    mh, spawned, tmp, *_ = lab
    scenario = load_scenario(None, MULTIHOST)
    blocks = spread(scenario.robots.count, 3)
    assert [len(b) for b in blocks] == [4, 3, 3]
    launcher = mh.start_run("hosts3", MULTIHOST, logs=tmp / "logs", blocks=blocks)
    code = launcher.wait(timeout=300)
    out = (tmp / "hosts3-launcher.log").read_text()
    assert code == 0, out
    assert f"10 robots (4 started here) on {LOCAL}" in out and "converged after" in out and "0 sequence gaps" in out
    for i in range(4, 10):  # the other hosts' robots stop on the world's stop message
        proc = next(p for p in spawned.procs if p.args[-1] == str(i) and "agents" in p.args)
        assert proc.wait(timeout=30) == 0, (tmp / f"hosts3-robot{i}.log").read_text()
        assert not alive(proc.pid)
    run = read_run(tmp / "logs" / "hosts3.mcap")
    assert run.damage.ok, run.damage.describe()
    final = run.last_truth
    assert final is not None and final.alive.all()
    truth = compute_truth(scenario)
    one_host = summary(run_lockstep(scenario, truth), truth)
    assert one_host["converged"] == 1.0
    cost = float(run.truth_series.cost[-1])
    assert cost == pytest.approx(one_host["cost"], rel=0.02)
    (tmp / "figures.json").write_text(json.dumps({"multihost_cost": cost, "one_host_cost": one_host["cost"]}))
    print(
        f"\nmulti-host cost {cost:.6f}, one-host (lockstep) {one_host['cost']:.6f}, ratio {cost / one_host['cost']:.4f}"
    )


def test_the_namespaces_are_gone_after_the_hosts_are_removed(tmp_path):
    import subprocess

    hosts = Hosts(2)
    with hosts:
        names = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())
        assert set(hosts.names) | {hosts.hub} <= names
        proc = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                hosts.names[1],
                "python3",
                "-c",
                f"import socket; socket.create_connection(('{hosts.address(0)}', 9), 1)",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert "Connection refused" in proc.stderr  # host 1 reaches host 0's stack (nothing listens on 9)
    names = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())
    assert not (set(hosts.names) | {hosts.hub}) & names
    assert Path(tmp_path).exists()
