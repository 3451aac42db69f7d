"""Sweep points on a Dask distributed cluster (``rac sweep --scheduler tcp://HOST:PORT``, or ``local``).

Each point is one task running ``sweeps.run_point``, exactly as the local backends do, so a lockstep point
gives the same row byte for byte wherever it runs. A worker that dies mid-point costs nothing: the
scheduler runs its points again on another worker, and the sweep counts them (the scheduler's
``suspicious`` count: how many times a worker died while holding the task). The workers need this
project installed (``pip install .``) and one BLAS thread each (``OPENBLAS_NUM_THREADS=1`` and the like).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from protocol.errors import ConfigError, RuntimeFailure

CONNECT_TIMEOUT_S = 30.0


def check_scheduler(address: str) -> str:
    """``tcp://HOST:PORT`` (a running scheduler) or ``local`` / ``local:N`` (a cluster of N workers here)."""
    if address == "local" or (address.startswith("local:") and address[6:].isdigit() and int(address[6:]) > 0):
        return address
    host, _, port = address.removeprefix("tcp://").rpartition(":")
    if not address.startswith("tcp://") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError("--scheduler", "tcp://HOST:PORT of a Dask scheduler, or local[:WORKERS]", address)
    return address


@contextmanager
def dask_client(address: str, *, timeout: float = CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """A client of the scheduler at ``address``; for ``local[:N]``, of a cluster of N single-threaded worker
    processes on 127.0.0.1 (no dashboard), made for the sweep and closed after it."""
    from distributed import Client, LocalCluster

    check_scheduler(address)
    cluster = None
    try:
        if address.startswith("local"):
            workers = int(address[6:]) if ":" in address else max(1, os.cpu_count() or 1)
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, host="127.0.0.1", dashboard_address=None, processes=True
            )
            address = cluster.scheduler_address
        try:
            client = Client(address, timeout=timeout)
        except OSError as exc:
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
    client: Any, func: Callable[..., dict], jobs: list[tuple], *, on_row: Callable[[dict], None]
) -> tuple[list[dict], int]:
    """``func(*job)`` for every job as one task each; ``on_row`` sees each row as it arrives. Returns the
    rows (in completion order) and how many times a point was run again after its worker died."""
    from distributed import as_completed

    token = secrets.token_hex(4)
    futures = [client.submit(func, *job, key=f"rac-point-{token}-{k}", pure=False) for k, job in enumerate(jobs)]
    rows = []
    try:
        for future in as_completed(futures):
            row = future.result()
            rows.append(row)
            on_row(row)
        retried = client.run_on_scheduler(_suspicious, keys=[f.key for f in futures])
    finally:
        client.cancel(futures)
    return rows, sum(retried.values())
