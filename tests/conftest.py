"""Shared fixtures: small scenarios that run in seconds, one cache of ground truth per session, the
Hypothesis profiles, and the one small real run that the tests reading a log share."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from protocol.lifecycle import pin_blas

pin_blas()  # before numpy is imported

from protocol.config import load_scenario  # noqa: E402 (BLAS threads first)
from protocol.scenario import Scenario  # noqa: E402

# Hypothesis: the same examples on every run unless asked to explore (pytest --hypothesis-profile=explore).
# Examples an exploration finds are pinned with @example in the tests.
settings.register_profile(
    "ci", derandomize=True, database=None, deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "explore", max_examples=2000, deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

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


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: a worker per core, and one more. The real-time worker keeps part of its core idle while
    its robots wait on the clock; the extra worker fills it (measured on 2 cores: 273 s against 286 s, with
    no idle second after the first 10, against 11-38% idle over two minutes)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return cores + 1


def is_realtime(item: pytest.Item) -> bool:
    """Its robots run against the wall clock: marked so, or it reads the session's real run."""
    return item.get_closest_marker("realtime") is not None or "real_run" in getattr(item, "fixturenames", ())


def realtime_group(item: pytest.Item) -> str:
    """The real-time worker's group, or with ``@pytest.mark.realtime("lifecycle")`` a second one: tests of how
    processes start, die and stop, whose assertions (exit statuses, messages, what the log holds) do not
    depend on the run keeping time, so that they can share the machine with a timed run."""
    marker = item.get_closest_marker("realtime")
    return "realtime" if marker is None or not marker.args else f"realtime-{marker.args[0]}"


def shares_a_module_fixture(item: pytest.Item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(d[-1].scope == "module" for d in info.name2fixturedefs.values() if d)


@pytest.hookimpl(tryfirst=True)  # before -m selects: the markers added here count
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """How xdist shares the tests out (pyproject: --dist loadgroup, no reordering):

    - real-time tests share one worker, in order: two runs at once on two cores would each miss ticks, and a
      timed run would then say little. The lifecycle tests (``realtime("lifecycle")``: signals, deaths, a full
      disk, the README's launch recipes) share a second worker; other tests that start processes (lockstep
      workers, log tools) run on any worker;
    - the tests of a module that share a module-scoped fixture run on one worker, so it is built once;
    - the real-time tests go first, then the slow ones, so that no worker starts a long one near the end.
    """
    for item in items:
        if is_realtime(item):
            item.add_marker(pytest.mark.processes)
            item.add_marker(pytest.mark.xdist_group(realtime_group(item)))
        elif shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    items.sort(key=lambda item: 0 if is_realtime(item) else 1 if item.get_closest_marker("slow") else 2)


class Capture:
    """A log sink that keeps every record (topic, record, stamps), to replay them into a RunLog later."""

    def __init__(self) -> None:
        self.records: list[tuple[str, object, dict]] = []

    def add(self, topic: str, record: object, **stamps: int) -> None:
        self.records.append((topic, record, stamps))


def small_scenario(*overrides: str) -> Scenario:
    """Four robots, a 6 x 6 basis and a coarse grid: a whole robust run takes a few seconds."""
    return load_scenario(None, [*SMALL, *overrides])


def rac_in_process(*args: str) -> subprocess.CompletedProcess:
    """``rac ARGS`` run by the CLI's own ``main`` in this process, its status and output given as
    ``subprocess.run`` gives them. For quick commands, which in a child would spend most of their CPU importing
    (about 0.7 s each); the README's commands and the real runs keep their own processes."""
    from world import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = cli.main(list(args))
        except SystemExit as exc:  # argparse's usage errors end this way
            status = exc.code if isinstance(exc.code, int) else 2
    return subprocess.CompletedProcess(["rac", *args], int(status), out.getvalue(), err.getvalue())


@pytest.fixture(autouse=True, scope="session")
def _truth_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """LP and k-means results go to this session's temporary folder, never to ~/.cache (child processes
    inherit it). Under xdist the workers share one, so that each scenario's are solved once (the cache's
    writes are atomic renames)."""
    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "rac-truth"
    folder.mkdir(exist_ok=True)
    os.environ["RAC_CACHE_DIR"] = str(folder)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present on this machine")
    return SHARED_DATA


REAL_RUN = [*SMALL, "run.duration=30.0", "network.speedup=2"]


@pytest.fixture(scope="session")
def real_run(tmp_path_factory):
    """One small real run (router, world, recorder, 4 robot processes), shared by every test that reads a
    log: (launcher exit status, logs folder, pids of its processes, path of the MCAP file, launcher output)."""
    from procs import Spawned, pids_of

    tmp = tmp_path_factory.mktemp("real-run")
    spawned = Spawned()
    args = ["-m", "world.cli", "run", "--logs", str(tmp), "--run-id", "clean"]
    # in real time: at twice it, the suite's own load at its start made the world miss 74 of 535 ticks in
    # one CI run of three, and the robots settled elsewhere (cost 1.16 of lockstep's)
    for override in [*REAL_RUN, "network.speedup=1"]:
        args += ["-s", override]
    try:
        proc = spawned.start(args, log=tmp / "launcher.log")
        code = proc.wait(timeout=300)
        pids = pids_of(tmp / "clean.d")
    finally:
        spawned.reap()
    return code, tmp, pids, tmp / "clean.mcap", (tmp / "launcher.log").read_text()


@pytest.fixture(scope="session")
def lockstep_log(tmp_path_factory) -> Path:
    """A small robust run in lockstep, written as a log in the recorder's format (seconds, no processes)."""
    from world.experiments.runs import lockstep_to_mcap
    from world.sim.truth import compute_truth

    scenario = small_scenario("run.duration=30.0")
    path = tmp_path_factory.mktemp("lockstep-log") / "lockstep.mcap"
    lockstep_to_mcap(scenario, compute_truth(scenario), path)
    return path
