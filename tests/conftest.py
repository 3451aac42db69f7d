"""Shared fixtures: small scenarios that run in seconds, and a persistent cache for the LP."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from protocol.config import Scenario, load_scenario  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

SMALL = [
    "robots.count=4",
    "basis.per_side=6",
    "integration.resolution=60",
    "truth.lp_resolution=30",
    "truth.verify_resolution=90",
    "truth.kmeans_restarts=5",
    "truth.metrics_interval=0.25",
    "run.duration=40.0",
    "control.tdma_period=0.4",
]


def small_scenario(*overrides: str) -> Scenario:
    """Four robots, a 6 x 6 basis and a coarse grid: a whole robust run takes a few seconds."""
    return load_scenario(None, [*SMALL, *overrides])


@pytest.fixture(autouse=True, scope="session")
def _truth_cache(tmp_path_factory: pytest.TempPathFactory, pytestconfig: pytest.Config) -> None:
    """LP and k-means results persist between test sessions in .pytest_cache, never in ~/.cache."""
    os.environ["RAC_CACHE_DIR"] = str(pytestconfig.cache.mkdir("rac-truth"))


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present on this machine")
    return SHARED_DATA


REAL_RUN = [*SMALL, "run.duration=30.0"]


@pytest.fixture(scope="session")
def real_run(tmp_path_factory):
    """One small real run (router, world, recorder, 4 robot processes), shared by every test that reads a
    log: (launcher exit status, logs folder, pids of its processes, path of the MCAP file, launcher output)."""
    from procs import Spawned, pids_of

    tmp = tmp_path_factory.mktemp("real-run")
    spawned = Spawned()
    args = ["-m", "world.cli", "run", "--logs", str(tmp), "--run-id", "clean"]
    for override in REAL_RUN:
        args += ["-s", override]
    try:
        proc = spawned.start(args, log=tmp / "launcher.log")
        code = proc.wait(timeout=300)
        pids = pids_of(tmp / "clean.d")
    finally:
        spawned.reap()
    return code, tmp, pids, tmp / "clean.mcap", (tmp / "launcher.log").read_text()
