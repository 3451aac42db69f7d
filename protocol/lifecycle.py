"""Process plumbing shared by every entry point: BLAS threads, logging, signals, the parent's death."""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import os
import signal
import time
from collections.abc import Callable

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
LEASE_S = 1.0  # a Zenoh session's lease: a hung process is seen gone in about a second
LEASE_ENV = "RAC_ZENOH_LEASE_S"  # the launcher's choice for a run's processes (see ``lease_for``)
ROBOTS_PER_LEASE_SECOND = 25


def lease_for(robots: int) -> float:
    """A run's session lease (s): 1 s up to 25 robots, then longer in proportion. With 100 processes on two
    cores a process can wait more than a second for the CPU at times; its session must not lapse then
    (measured: one lapse in a 100-robot run at 1 s). A hung process is seen gone that much later."""
    return max(LEASE_S, robots / ROBOTS_PER_LEASE_SECOND)


def session_lease() -> float:
    """This process's session lease: $RAC_ZENOH_LEASE_S when the launcher set it (0.2 to 60 s), else LEASE_S."""
    raw = os.environ.get(LEASE_ENV)
    try:
        value = float(raw) if raw else LEASE_S
    except ValueError:
        value = LEASE_S
    return min(60.0, max(0.2, value)) if math.isfinite(value) else LEASE_S


class ExitStatus(enum.IntEnum):
    """Exit status of every command and process of the project."""

    OK = 0  # done; for runs: converged; for rac check: every property holds
    FAILED = 1  # a run, a process or a property failed; an error met once the work had started
    USAGE = 2  # bad input or usage (scenario, files, arguments, paths), found before any work; only that
    NOT_CONVERGED = 3  # a run reached its time limit without converging
    UNDECIDED = 4  # rac check: some property could not be decided, none is false
    INTERRUPTED = 130  # Ctrl-C or SIGTERM


def pin_blas() -> None:
    """One BLAS thread per process: many processes share two cores. Call before numpy is imported."""
    for var in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(var, "1")


def child_env() -> dict[str, str]:
    """The environment of a child process: one BLAS thread, unbuffered output."""
    env = dict(os.environ)
    env.update({var: "1" for var in BLAS_THREAD_VARIABLES})
    env["PYTHONUNBUFFERED"] = "1"
    return env


LOG_LEVEL_VARIABLE = "RAC_LOG_LEVEL"  # DEBUG, INFO or WARNING: what ``rac -v`` and ``-q`` hand to the processes


def configure_logging(role: str, *, verbose: bool = False, quiet: bool = False) -> None:
    """Log lines on stderr: debug with ``verbose``, warnings only with ``quiet``, else $RAC_LOG_LEVEL's
    level (info when unset or not a level). The choice is handed to the processes this one starts."""
    if verbose or quiet:
        os.environ[LOG_LEVEL_VARIABLE] = "DEBUG" if verbose else "WARNING"
    name = os.environ.get(LOG_LEVEL_VARIABLE, "INFO")
    level = {"DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARNING": logging.WARNING}.get(name, logging.INFO)
    logging.basicConfig(level=level, format=f"%(asctime)s {role}[%(process)d] %(levelname)s %(name)s: %(message)s")


def on_stop_signals(callback: Callable[[], None]) -> None:
    """Run ``callback`` on SIGTERM and SIGINT (in the running loop, main thread only)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, callback)
        except (NotImplementedError, RuntimeError):  # not the main thread, e.g. in tests
            pass


async def parent_gone(pid: int, *, every: float = 0.5) -> None:
    """Return once the process that started us (``pid``) has died and we were re-parented."""
    while os.getppid() == pid:
        await asyncio.sleep(every)


def run_main(main: Callable[[], int], role: str) -> int:
    """Run an entry point; with $RAC_PROFILE_DIR set, under cProfile, dumping ``<role>-<pid>.prof`` there.
    The profile counts the main thread's CPU time (not wall time: waiting costs nothing)."""
    profile_dir = os.environ.get("RAC_PROFILE_DIR")
    if not profile_dir:
        return main()
    import cProfile

    profiler = cProfile.Profile(time.thread_time)
    try:
        return profiler.runcall(main)
    finally:
        profiler.dump_stats(os.path.join(profile_dir, f"{role}-{os.getpid()}.prof"))
