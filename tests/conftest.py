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
