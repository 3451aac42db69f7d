"""``network.speedup = "auto"``: the speed-up this machine's cores sustain for a team.

The launcher measures the two costs that grow with the scenario, in a child process pinned like the
robots (one BLAS thread): the median control step and the world's tick, over a short lockstep run of
the scenario itself. The rest of the CPU a run takes was measured once per message and per process
(``rac bench processes``; the constants below) and is added to them. The speed-up is the one at which
the whole run would use ``UTILISATION`` of the cores, never above real time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

RUNTIME_MS_PER_TICK = 1.4
"""A robot process's CPU per tick beyond its control step: taking in ~6 messages, publishing 2, its loop
(rac bench processes, 10 robots: 3.2 ms per tick against a 1.8 ms mean step)."""
IDLE_CORES_PER_ROBOT = 0.003
"""A connected robot process's CPU per wall second between ticks (its Zenoh session, timers)."""
MESSAGE_MS = 0.05
"""CPU per message of the run beyond the robots and the world: the router's forwarding and the recorder's
decoding and writing (10 robots: router and recorder about 1 CPU s each per 4000 messages)."""
UTILISATION = 0.8
"""The share of the cores a run may plan to use; the rest absorbs bursts (every robot steps at once)."""
CALIBRATION_TICKS = 30


@dataclass(frozen=True)
class Costs:
    """What one tick of this scenario costs here (CPU ms), and what the machine offers."""

    robots: int
    cores: int
    dt: float
    step_ms: float  # median control step
    world_ms: float  # the world's tick: dynamics, sensors, topology, ground truth


def messages_per_tick(n: int) -> float:
    """Each robot's state (to the world, the recorder and ~6 neighbours) and command; its observation."""
    return n * (8 + 2 + 2)


def choose_speedup(costs: Costs) -> tuple[float, str]:
    """(speed-up, why): the largest at which the run needs at most UTILISATION of the cores, at most 1."""
    n = costs.robots
    per_tick_ms = n * (costs.step_ms + RUNTIME_MS_PER_TICK) + costs.world_ms + messages_per_tick(n) * MESSAGE_MS
    spare = costs.cores * UTILISATION - n * IDLE_CORES_PER_ROBOT
    raw = spare * costs.dt * 1e3 / per_tick_ms if spare > 0 else 0.0
    speedup = min(1.0, max(0.01, round(raw, 2 if raw < 0.1 else 1 if raw >= 1 else 2)))
    why = (f"{costs.cores} cores at {UTILISATION:.0%}; a tick ({costs.dt * 1e3:g} ms simulated) costs {n} robots x "
           f"({costs.step_ms:.2f} ms step + {RUNTIME_MS_PER_TICK} ms runtime) + world {costs.world_ms:.1f} ms + "
           f"{messages_per_tick(n):.0f} messages x {MESSAGE_MS} ms = {per_tick_ms:.0f} ms of CPU")
    if raw > 1.0:
        why += " (real time is the most auto picks)"
    return speedup, why


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def measure_costs(scenario_toml: Path, *, timeout: float = 120.0) -> Costs:
    """Run the calibration in a child process pinned like a robot process."""
    from protocol.errors import RuntimeFailure
    from protocol.lifecycle import child_env

    proc = subprocess.run([sys.executable, "-m", "world.nodes.speedup", str(scenario_toml)], capture_output=True,
                          text=True, timeout=timeout, env=child_env())
    if proc.returncode != 0:
        raise RuntimeFailure(f"network.speedup auto: the calibration failed: {proc.stderr.strip()[-500:]}")
    return Costs(**json.loads(proc.stdout))


def calibrate(scenario_toml: Path) -> Costs:
    """A short lockstep run of the scenario: its median control step and the rest of a tick's time."""
    import numpy as np

    from protocol.config import load_scenario, replace_in
    from world.sim.lockstep import run_lockstep
    from world.sim.truth import compute_truth

    scenario = load_scenario(scenario_toml)
    truth = compute_truth(scenario, base_dir=scenario_toml.parent)
    short = replace_in(scenario, **{"run.duration": CALIBRATION_TICKS * scenario.run.dt})
    steps: list[float] = []
    started = time.perf_counter()  # the same clock as the step times
    result = run_lockstep(short, truth, step_times=steps)
    total = time.perf_counter() - started
    ticks = max(1, len(result.trajectory))
    world_ms = max(0.0, (total - float(np.sum(steps))) / ticks * 1e3)
    return Costs(robots=scenario.robots.count, cores=usable_cores(), dt=scenario.run.dt,
                 step_ms=float(np.median(steps)) * 1e3 if steps else 0.0, world_ms=world_ms)


if __name__ == "__main__":
    print(json.dumps(asdict(calibrate(Path(sys.argv[1])))))
