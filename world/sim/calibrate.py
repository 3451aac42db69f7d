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

from protocol.config import load_scenario, replace_in
from world.sim.lockstep import run_lockstep
from world.sim.truth import compute_truth

CALIBRATION_TICKS = 30


def calibrate(scenario_toml: Path) -> dict[str, Any]:
    """A short lockstep run of the scenario: its median control step and the rest of a tick's time (ms),
    with the team size, the usable cores and dt (the fields of ``world.nodes.speedup.Costs``)."""
    scenario = load_scenario(scenario_toml)
    truth = compute_truth(scenario, base_dir=scenario_toml.parent)
    short = replace_in(scenario, **{"run.duration": CALIBRATION_TICKS * scenario.run.dt})
    steps: list[float] = []
    started = time.perf_counter()  # the clock of the step times
    result = run_lockstep(short, truth, step_times=steps)
    total = time.perf_counter() - started
    ticks = max(1, len(result.trajectory))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return {
        "robots": scenario.robots.count,
        "cores": cores,
        "dt": scenario.run.dt,
        "step_ms": float(np.median(steps)) * 1e3 if steps else 0.0,
        "world_ms": max(0.0, (total - float(np.sum(steps))) / ticks * 1e3),
    }


if __name__ == "__main__":
    print(json.dumps(calibrate(Path(sys.argv[1]))))
