"""Process plumbing shared by every entry point: BLAS threads, logging, signals, the parent's death."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
from collections.abc import Callable


def pin_blas() -> None:
    """One BLAS thread per process: many processes share two cores. Call before numpy is imported."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def configure_logging(role: str, *, verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {role}[%(process)d] %(levelname)s %(name)s: %(message)s")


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
    """Run an entry point; with $RAC_PROFILE_DIR set, under cProfile, dumping ``<role>-<pid>.prof`` there."""
    profile_dir = os.environ.get("RAC_PROFILE_DIR")
    if not profile_dir:
        return main()
    import cProfile

    profiler = cProfile.Profile()
    try:
        return profiler.runcall(main)
    finally:
        profiler.dump_stats(os.path.join(profile_dir, f"{role}-{os.getpid()}.prof"))
