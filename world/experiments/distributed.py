"""Sweep points on a Dask distributed cluster (``rac sweep --scheduler tcp://HOST:PORT``, or ``local``).

Each point is one task running ``sweeps.run_point``, exactly as the local backends do, so a lockstep point
gives the same row byte for byte wherever it runs. A worker that dies mid-point costs nothing: the
scheduler runs its points again on another worker, and the sweep counts them (the scheduler's
``suspicious`` count: how many times a worker died while holding the task). The workers need this
project installed (``pip install .``) and one BLAS thread each (``OPENBLAS_NUM_THREADS=1`` and the like).
"""

from __future__ import annotations

import os
import re
import secrets
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from protocol.errors import ConfigError, RuntimeFailure

CONNECT_TIMEOUT_S = 30.0  # to connect, and for the scheduler's first words
POINT_TIMEOUT_S = 3600.0  # the longest wait for the next point to finish
_HOST = re.compile(
    r"^(?:[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)
_WORKERS_MAX = 256


@dataclass(frozen=True)
class Scheduler:
    """Where a sweep's points run, and how long each wait on it may take."""

    address: str
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    point_timeout_s: float = POINT_TIMEOUT_S


def check_scheduler(address: str) -> str:
    """``tcp://HOST:PORT`` (a running scheduler: a host name or IPv4 address, no user, password or path)
    or ``local`` / ``local:N`` (a cluster of N workers here, 1 to 256); ConfigError for anything else."""
    if address == "local" or (
        address.startswith("local:") and address[6:].isascii() and address[6:].isdigit()
        and 0 < int(address[6:]) <= _WORKERS_MAX
    ):  # fmt: skip
        return address
    rest = address.removeprefix("tcp://")
    host, _, port = rest.rpartition(":")
    ok = (
        address.startswith("tcp://") and _HOST.fullmatch(host) is not None and port.isascii() and port.isdigit()
        and len(port) <= 5 and 0 < int(port) < 65536
    )  # fmt: skip
    if not ok:
        raise ConfigError(
            "--scheduler", "tcp://HOST:PORT of a Dask scheduler (no user or path), or local[:1-256]", address
        )
    return address


def probe_scheduler(address: str, timeout: float) -> None:
    """RuntimeFailure, in one line, unless the peer at ``tcp://HOST:PORT`` completes Dask's own handshake
    within ``timeout``. Dask's client waits on a peer that accepts and says nothing for ever, and reads a
    garbage or huge frame as whatever it claims to be: here a deadline cancels the wait, and what the peer
    sends ends the probe with the reason."""
    import asyncio

    from distributed.comm import connect

    async def handshake() -> None:
        comm = await asyncio.wait_for(connect(address, timeout=timeout), timeout)
        await comm.close()

    try:
        asyncio.run(handshake())
    except TimeoutError:
        raise RuntimeFailure(
            f"no Dask scheduler answered at {address} within {timeout:g} s (--scheduler-timeout)"
        ) from None
    except (OSError, EOFError, ValueError, TypeError, KeyError, MemoryError, struct.error) as exc:
        raise RuntimeFailure(f"no Dask scheduler at {address} ({type(exc).__name__}: {str(exc)[:200]})") from None


def local_cluster(workers: int) -> Any:
    """A Dask LocalCluster of ``workers`` single-threaded worker processes on 127.0.0.1, no dashboard. Its
    scheduler's HTTP server (health, metrics) takes a free loopback port: Dask's own default, 8787, may be
    another cluster's on the same machine (Dask then warns and moves, a test's warnings-as-errors fail)."""
    from distributed import LocalCluster

    return LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        host="127.0.0.1",
        processes=True,
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
    )


@contextmanager
def dask_client(scheduler: Scheduler | str) -> Iterator[Any]:
    """A client of the scheduler; for ``local[:N]``, of a cluster of N single-threaded worker processes on
    127.0.0.1 (no dashboard), made for the sweep and closed after it."""
    from distributed import Client

    scheduler = Scheduler(scheduler) if isinstance(scheduler, str) else scheduler
    address = check_scheduler(scheduler.address)
    cluster = None
    try:
        if address.startswith("local"):
            workers = int(address[6:]) if ":" in address else max(1, os.cpu_count() or 1)
            cluster = local_cluster(workers)
            address = cluster.scheduler_address
        else:
            probe_scheduler(address, scheduler.connect_timeout_s)
        try:
            client = Client(address, timeout=scheduler.connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise RuntimeFailure(f"no Dask scheduler at {address} ({exc})") from None
        with client:
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def _suspicious(dask_scheduler: Any, keys: list[str]) -> dict[str, int]:
    """On the scheduler: how many times a worker died holding each of ``keys``."""
    out = {}
    for key in keys:
        ts = dask_scheduler.tasks.get(key)
        if ts is not None and ts.suspicious:
            out[key] = int(ts.suspicious)
    return out


def run_on_dask(
    client: Any,
    func: Callable[..., dict],
    jobs: list[tuple],
    *,
    on_row: Callable[[dict], None],
    point_timeout_s: float = POINT_TIMEOUT_S,
) -> tuple[list[dict], int]:
    """``func(*job)`` for every job as one task each; ``on_row`` sees each row as it arrives. Returns the
    rows (in completion order) and how many times a point was run again after its worker died. If no
    point finishes for ``point_timeout_s`` (no workers, all stuck), RuntimeFailure says so."""
    from distributed import wait

    token = secrets.token_hex(4)
    futures = [client.submit(func, *job, key=f"rac-point-{token}-{k}", pure=False) for k, job in enumerate(jobs)]
    rows = []
    try:
        pending = set(futures)
        while pending:
            try:
                done, pending = wait(pending, timeout=point_timeout_s, return_when="FIRST_COMPLETED")
            except TimeoutError:
                raise RuntimeFailure(
                    f"no point of the sweep finished in {point_timeout_s:g} s (--point-timeout): "
                    f"{len(pending)} of {len(futures)} still waiting on the scheduler's workers"
                ) from None
            for future in done:
                row = future.result()
                rows.append(row)
                on_row(row)
        retried = client.run_on_scheduler(_suspicious, keys=[f.key for f in futures])
    finally:
        client.cancel(futures)
    return rows, sum(retried.values())
