"""``network.speedup = "auto"``: the speed-up this machine's cores sustain for a team.

The launcher measures the two costs that grow with the scenario, in a child process pinned like the
robots (one BLAS thread, ``python -m world.sim.calibrate``): the median control step and the world's
tick, over a short lockstep run of the scenario itself. The rest of the CPU a run takes was measured
once per message and per process (``rac bench processes``; the constants below) and is added to them.
The speed-up is the one at which the whole run would use ``UTILISATION`` of the cores, at most 1. On a
virtual machine the cores are those its hypervisor leaves it: the CPU stolen while the run prepares is
taken off (``world.nodes.steal``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from protocol.errors import WireError
from protocol.files import open_regular
from protocol.wire import decode
from world.nodes.steal import WORTH_SAYING

log = logging.getLogger(__name__)

RUNTIME_MS_PER_TICK = 2.5
"""A robot process's CPU per tick beyond its calibrated control step: taking in ~6 messages, publishing 2,
its loop, and the step's own slowdown among busy neighbours. rac bench processes, 2026-12-19, against
calibrated steps of 0.93-0.98 ms: 2.4-2.5 ms at 10 and 25 robots on a fast host and 3.1 on a slow one
(where 2.0 chose 0.64 at 25 robots and the world missed 5.2% of its ticks; at 0.55, 0.7%), 1.9-2.8 at 50,
2.0 at 100."""
IDLE_CORES_PER_ROBOT = 0.003
"""A connected robot process's CPU per wall second between ticks (its Zenoh session, timers)."""
MESSAGE_MS = 0.05
"""CPU per message of the run beyond the robots and the world: the router's forwarding and the recorder's
decoding and writing (10 robots: router and recorder about 1 CPU s each per 4000 messages)."""
CALIBRATION_VERSION = 4  # 4: the costs in thread CPU time, not wall time
"""Part of the cache key: a change to what the calibration measures is measured again."""
UTILISATION = 0.65
"""The share of the cores a run may plan to use; the rest absorbs bursts (every robot steps at once).
Measured (rac bench processes, 2 cores): at 80% the world missed 4-6% of its ticks at 25 and 50 robots;
at 67%, 0.9% at 100."""
STEAL_MAX = 0.8
"""The stolen share of the CPU auto believes at most; beyond it the measurement is a moment's."""
SLOWDOWN_RANGE = (0.5, 3.0)
"""The host's speed against its calibration's, as far as it is believed: beyond this the probe is noise."""


@dataclass(frozen=True)
class Costs:
    """What one tick of this scenario costs here (CPU ms), and what the machine offers."""

    robots: int
    cores: int
    dt: float
    step_ms: float  # median control step
    world_ms: float  # the world's tick: dynamics, sensors, topology, ground truth
    probe_ms: float = 0.0  # world.sim.calibrate.host_probe_ms when these were measured (0: not known)


def messages_per_tick(n: int) -> float:
    """Each robot's state (to the world, the recorder and ~6 neighbours) and command; its observation."""
    return n * (8 + 2 + 2)


def host_slowdown(costs: Costs, probe_ms: float | None) -> float:
    """How much more CPU the same work takes on this host now than when ``costs`` were measured: the ratio
    of the two probes, within SLOWDOWN_RANGE (1 when either is unknown)."""
    if not probe_ms or costs.probe_ms <= 0:
        return 1.0
    low, high = SLOWDOWN_RANGE
    return min(high, max(low, probe_ms / costs.probe_ms))


def choose_speedup(costs: Costs, probe_ms: float | None = None, *, steal: float | None = None) -> tuple[float, str]:
    """(speed-up, why): the largest at which the run needs at most UTILISATION of the cores, at most 1, with
    every CPU cost scaled by the host's slowdown since the calibration (``probe_ms``: the probe now) and
    the cores reduced by the share the hypervisor is stealing (``steal``, measured while the run prepared)."""
    n = costs.robots
    slow = host_slowdown(costs, probe_ms)
    stolen = min(STEAL_MAX, max(0.0, steal or 0.0))
    cost_ms = n * (costs.step_ms + RUNTIME_MS_PER_TICK) + costs.world_ms + messages_per_tick(n) * MESSAGE_MS
    per_tick_ms = cost_ms * slow
    spare = costs.cores * (1.0 - stolen) * UTILISATION - n * IDLE_CORES_PER_ROBOT * slow
    raw = spare * costs.dt * 1e3 / per_tick_ms if spare > 0 else 0.0
    speedup = min(1.0, max(0.01, round(raw, 2 if raw < 0.1 else 1 if raw >= 1 else 2)))
    why = (
        f"{costs.cores} cores at {UTILISATION:.0%}; a tick ({costs.dt * 1e3:g} ms simulated) costs {n} robots x "
        f"({costs.step_ms:.2f} ms step + {RUNTIME_MS_PER_TICK} ms runtime) + world {costs.world_ms:.1f} ms + "
        f"{messages_per_tick(n):.0f} messages x {MESSAGE_MS} ms = {cost_ms:.0f} ms of CPU"
    )
    if slow != 1.0:
        why += f", x {slow:.2f} for this host's speed now against its calibration's = {per_tick_ms:.0f} ms"
    if stolen >= WORTH_SAYING:
        why += f"; the hypervisor is stealing {stolen:.0%} of the CPU, so {costs.cores * (1.0 - stolen):.2f} cores"
    if raw > 1.0:
        why += " (real time is the most auto picks)"
    return speedup, why


def measure_costs(scenario_toml: Path, *, cache: Path | None = None, timeout: float = 120.0) -> tuple[Costs, bool]:
    """(costs, whether they came from ``cache``): the calibration runs in a child process pinned like a
    robot process, once per scenario and machine; a damaged cache entry is measured again."""
    from protocol.errors import RuntimeFailure
    from protocol.lifecycle import child_env

    cached = read_cached(cache) if cache is not None else None
    if cached is not None:
        return cached, True
    proc = subprocess.run(
        [sys.executable, "-m", "world.sim.calibrate", str(scenario_toml)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=child_env(),
    )
    if proc.returncode != 0:
        raise RuntimeFailure(f"network.speedup auto: the calibration failed: {proc.stderr.strip()[-500:]}")
    try:
        costs = decode(Costs, proc.stdout.encode())
    except WireError as exc:
        raise RuntimeFailure(f"network.speedup auto: the calibration printed no costs: {exc}") from None
    if cache is not None:
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(asdict(costs)))
        except OSError as exc:
            log.warning("could not cache the calibration in %s: %s", cache, exc)
    return costs, False


def read_cached(cache: Path) -> Costs | None:
    """The costs kept in ``cache``, or None when it is missing or damaged (then they are measured again)."""
    try:
        with open_regular(cache) as handle:  # a FIFO in its place must not block the launch
            return decode(Costs, handle.read(1 << 20))
    except FileNotFoundError:
        return None
    except (OSError, WireError) as exc:
        log.warning("the calibration cache %s is unusable (%s): measuring again", cache, exc)
        return None


def calibration_cache(scenario_toml: str, cache_dir: Path) -> Path:
    """Where the costs of this scenario (its resolved TOML) on this machine are kept."""
    key = f"{CALIBRATION_VERSION}|{platform.node()}|{os.cpu_count()}|{scenario_toml}"
    key = hashlib.sha256(key.encode()).hexdigest()[:20]
    return cache_dir / f"calibration-{key}.json"
