"""The costs ``network.speedup = "auto"`` needs, measured on this machine: ``python -m world.sim.calibrate
SCENARIO.toml`` prints them as JSON (the launcher runs it in a child pinned like a robot process)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from protocol.config import load_scenario, replace_in, with_algorithm
from world.sim.lockstep import run_lockstep
from world.sim.truth import compute_truth, nearest_centre

CALIBRATION_TICKS = 30
PROBE_ROUNDS = 7


def host_probe_ms(rounds: int = PROBE_ROUNDS) -> float:
    """How slow this host is now: the median thread CPU (ms) of a fixed numpy workload, nearest-centre passes
    over 40,000 points like the world's and the cells' integrals (no BLAS, so thread settings do not matter).
    On a shared host the same work takes up to twice the CPU at busy hours; the calibration keeps its own
    figure, and the launcher scales the cached costs by the ratio of its figure to that one."""
    rng = np.random.default_rng(0)
    points, centres = rng.random((40_000, 2)), rng.random((10, 2))
    times = []
    for _ in range(rounds):
        began = time.thread_time()
        for _ in range(3):
            nearest_centre(points, centres)
        times.append(time.thread_time() - began)
    return float(np.median(times)) * 1e3


def _timed(scenario, truth) -> tuple[float, float]:
    """(median control step, the rest of a tick) in CPU ms, over a short lockstep run. CPU time, as the
    robots report theirs: wall time would count what a hypervisor steals meanwhile, and that steal is
    planned for apart (``world.nodes.steal``). This process has one BLAS thread, so it is all one thread's."""
    short = replace_in(scenario, **{"run.duration": CALIBRATION_TICKS * scenario.run.dt})
    steps: list[float] = []
    started = time.thread_time()
    result = run_lockstep(short, truth, step_times=steps, step_clock=time.thread_time)
    total = time.thread_time() - started
    ticks = max(1, len(result.trajectory))
    step = float(np.median(steps)) if steps else 0.0
    return step * 1e3, max(0.0, (total - float(np.sum(steps))) / ticks * 1e3)


def calibrate(scenario_toml: Path) -> dict[str, Any]:
    """Short lockstep runs of the scenario: its median control step and the rest of a tick's time (ms),
    with the team size, the usable cores and dt (the fields of ``world.nodes.speedup.Costs``).

    A run's first ticks are partition steps, cheaper than cover's cell integrals, so the cover step is
    timed too, on the same team from t = 0 (``run.algorithm = standard``: the same integrals), and the
    dearer of the two is the step."""
    scenario = load_scenario(scenario_toml)
    truth = compute_truth(scenario, base_dir=scenario_toml.parent)
    step_ms, world_ms = _timed(scenario, truth)
    if scenario.run.algorithm == "robust":
        cover_ms, _ = _timed(with_algorithm(scenario, "standard"), truth)
        step_ms = max(step_ms, cover_ms)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return {
        "robots": scenario.robots.count,
        "cores": cores,
        "dt": scenario.run.dt,
        "step_ms": step_ms,
        "world_ms": world_ms,
        "probe_ms": host_probe_ms(),
    }


if __name__ == "__main__":
    print(json.dumps(calibrate(Path(sys.argv[1]))))
