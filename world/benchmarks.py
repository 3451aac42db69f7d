"""Benchmarks that print figures (never timed tests).

The machines are shared and noisy, so every timing is printed beside a reference measured in the
same run: a 225 x 225 Cholesky factorisation, the single most expensive operation of a control step.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from protocol.config import Scenario
from world.lockstep import run_lockstep
from world.truth import compute_truth


def reference_cholesky_ms(m: int = 225, repeats: int = 200) -> float:
    """Median time of one m x m Cholesky (LAPACK dpotrf) on this machine, now."""
    from agents.estimator import cholesky

    rng = np.random.default_rng(0)
    x = rng.standard_normal((m, 2 * m))
    a = x @ x.T / m + 1e-6 * np.eye(m)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        cholesky(a)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def bench_core(scenario: Scenario) -> dict[str, float]:
    """One robot's control step inside a full lockstep run, and the runner's speed."""
    truth = compute_truth(scenario)
    before = reference_cholesky_ms()
    step_times: list[float] = []
    started = time.perf_counter()
    result = run_lockstep(scenario, truth, step_times=step_times)
    wall = time.perf_counter() - started
    after = reference_cholesky_ms()
    ms = 1e3 * np.array(step_times)
    ticks = len(result.trajectory)
    ref = (before + after) / 2
    return {
        "robots": scenario.robots.count,
        "m": truth.geometry.basis.m,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "steps": len(ms),
        "step_median_ms": float(np.median(ms)),
        "step_p90_ms": float(np.percentile(ms, 90)),
        "step_mean_ms": float(ms.mean()),
        "reference_cholesky_ms": ref,
        "step_median_over_cholesky": float(np.median(ms)) / ref,
        "lockstep_wall_s": wall,
        "lockstep_ticks_per_s": ticks / wall,
        "lockstep_robot_steps_per_s": len(ms) / wall,
        "simulated_s": result.end_time,
        "simulated_over_wall": result.end_time / wall,
    }
