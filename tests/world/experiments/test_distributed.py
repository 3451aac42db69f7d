"""Sweeps on a Dask distributed cluster (a LocalCluster of worker processes on 127.0.0.1): 24 lockstep
points equal to the local backend's, byte for byte per point, while a worker is killed mid-sweep (its
points are run again, and counted); and the process backend running points at once, each on its own
router with its own run id."""

from __future__ import annotations

import os
import signal
import struct

import pytest
from conftest import rac_in_process, small_scenario

from protocol.errors import ConfigError, RuntimeFailure
from protocol.wire import dumps
from protocol.zenoh_transport import free_loopback_endpoint
from world.experiments.distributed import Scheduler, check_scheduler, dask_client, local_cluster
from world.experiments.sweeps import Axis, points_at_once, run_sweep

AXES = [Axis("faults.loss_rate", (0.0, 0.1, 0.2, 0.3))]
SEEDS = list(range(6))


def _same_outcome(row: dict) -> str:
    """A row without its wall-clock time, as bytes."""
    return dumps({k: v for k, v in row.items() if k != "wall_s"})


@pytest.mark.processes
def test_a_local_cluster_listens_on_loopback_only_and_not_on_dasks_default_port():
    """With Dask's default HTTP port (8787) taken, as by another cluster on the machine, a local cluster
    starts without a warning, and every socket this process listens on is a loopback one."""
    import socket
    import warnings

    import psutil

    holder = socket.socket()
    try:
        try:
            holder.bind(("127.0.0.1", 8787))
            holder.listen()
        except OSError:
            pass  # taken already: the case itself
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with local_cluster(1) as cluster:
                listening = [
                    c.laddr
                    for c in psutil.Process().net_connections(kind="inet")
                    if c.status == psutil.CONN_LISTEN and c.laddr.port != 8787
                ]
                assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    finally:
        holder.close()
    assert listening and all(addr.ip in ("127.0.0.1", "::1") for addr in listening), listening


@pytest.mark.processes
def test_24_lockstep_points_on_dask_equal_the_local_backend_despite_a_killed_worker():
    from distributed import Client

    scenario = small_scenario("run.duration=2.0", "faults.loss=bernoulli")
    local = run_sweep(scenario, AXES, SEEDS, workers=2, show_progress=False)
    with (
        local_cluster(2) as cluster,
        Client(cluster) as client,
    ):
        killed: list[int] = []

        def kill_a_busy_worker(row: dict) -> None:
            if killed:
                return
            busy = [w for w, keys in client.processing().items() if keys]
            pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
            os.kill(pid, signal.SIGKILL)  # the nanny starts a new worker; the scheduler re-runs its points
            killed.append(pid)

        stats: dict[str, int] = {}
        remote = run_sweep(
            scenario,
            AXES,
            SEEDS,
            scheduler=cluster.scheduler_address,
            stats=stats,
            on_row=kill_a_busy_worker,
            show_progress=False,
        )
    assert len(killed) == 1
    assert len(local) == len(remote) == 24 and stats["runs"] == 24
    assert stats["retried"] >= 1  # the killed worker's point(s), run again elsewhere
    assert len({r["digest"] for r in local}) >= len(SEEDS)  # different runs ...
    assert [_same_outcome(r) for r in remote] == [_same_outcome(r) for r in local]  # ... and the same on Dask
    assert sum(r["messages_lost"] for r in local) > 0


def test_scheduler_addresses_are_checked():
    assert check_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert check_scheduler("local:3") == "local:3"
    for bad in (
        "10.0.0.5:8786", "tcp://:8786", "tcp://host:port", "tcp://host:0", "local:0", "locals",
        "tcp://user:pw@host:8786", "tcp://host:8786/path", "tcp://ho st:8786", "tcp://host:\u0663", "local:\u00b2",
        "tcp://host:99999999", "local:100000",
    ):  # fmt: skip
        with pytest.raises(ConfigError, match="--scheduler: expected tcp://HOST:PORT of a Dask scheduler"):
            check_scheduler(bad)


def test_no_scheduler_is_a_clear_error():
    nowhere = "tcp://" + free_loopback_endpoint().removeprefix("tcp/")
    with pytest.raises(RuntimeFailure, match=f"no Dask scheduler (answered )?at {nowhere}"):
        with dask_client(Scheduler(nowhere, connect_timeout_s=1.0)):
            pass


class Peer:
    """A peer on a free loopback port that accepts, reads what it is sent, and answers ``reply`` (None:
    says nothing), holding each connection open."""

    def __init__(self, reply: bytes | None) -> None:
        import socket
        import threading

        self.reply, self.held = reply, []
        self.server = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.server.getsockname()[1]}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
                self.held.append(conn)
                if self.reply is not None:
                    conn.recv(65536)
                    conn.sendall(self.reply)
            except OSError:
                return

    def close(self) -> None:
        for conn in self.held:
            conn.close()
        self.server.close()


@pytest.mark.parametrize(
    "reply, said",
    [
        (None, "answered at tcp://127.0.0.1"),
        (b"\xff" * 64, "no Dask scheduler at"),
        (struct.pack("<QQ", 1, 2**62), "no Dask scheduler at"),  # a frame of 4 EiB
        (struct.pack("<Q", 2**40), "no Dask scheduler at"),  # a trillion frames
    ],
    ids=["silent", "garbage", "huge frame", "endless frames"],
)
def test_a_peer_that_is_no_scheduler_ends_the_sweep_with_one_line_in_its_timeout(reply, said, tmp_path):
    """A peer that accepts and says nothing hung the sweep for ever; garbage or a huge frame raised a
    ValueError or an ArrayMemoryError. Now: exit 1, one line, within the timeout."""
    import time

    peer = Peer(reply)
    try:
        started = time.monotonic()
        done = rac_in_process(
            "sweep", "-s", "robots.count=4", "-s", "basis.per_side=6", "-s", "integration.resolution=60",
            "-s", "truth.lp_resolution=30", "-s", "truth.verify_resolution=90", "-s", "truth.kmeans_restarts=5",
            "--param", "run.seed=0", "--seeds", "0", "--scheduler", peer.address, "--scheduler-timeout", "2",
            "--out", str(tmp_path / "sweep"),
        )  # fmt: skip
        took = time.monotonic() - started
    finally:
        peer.close()
    last = done.stderr.strip().splitlines()[-1]  # after the sweep's progress bar
    assert done.returncode == 1 and last.startswith("rac: error:") and said in last, done.stderr
    assert "Traceback" not in done.stderr
    assert took < 60


def test_process_points_run_at_once_as_the_cores_allow():
    ten = small_scenario("robots.count=10")
    assert points_at_once(ten, cores=2, limit=8) == 1  # 10 robots take about a core at real time
    assert points_at_once(ten, cores=8, limit=8) == 5
    assert points_at_once(small_scenario("robots.count=2"), cores=2, limit=8) == 3
    assert points_at_once(small_scenario("robots.count=2", "network.speedup=4"), cores=2, limit=8) == 1
    assert points_at_once(ten, cores=64, limit=4) == 4  # never more than --workers


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_process_points_run_concurrently_each_on_its_own_router(tmp_path):
    from world.analysis.runlog import read_run

    scenario = small_scenario("robots.count=2", "run.duration=6.0", "run.stop_on_convergence=false")
    assert points_at_once(scenario, cores=os.cpu_count() or 1, limit=2) == 2
    rows = run_sweep(scenario, [], [0, 1], backend="processes", workers=2, logs_dir=tmp_path, show_progress=False)
    assert [r.get("error") for r in rows] == [None, None]
    ids = {r["run_id"] for r in rows}
    assert len(ids) == 2
    spans = []
    for run_id in ids:
        run = read_run(tmp_path / f"{run_id}.mcap")
        assert run.damage.ok and run.scenario.robots.count == 2
        spans.append((min(c.first_ns for c in run.channels.values()), max(c.last_ns for c in run.channels.values())))
        routers = (tmp_path / f"{run_id}.d" / "router.log").read_text()
        assert "router listening on tcp/127.0.0.1:" in routers
    (a0, a1), (b0, b1) = spans
    assert a0 < b1 and b0 < a1  # the two runs overlapped in time
