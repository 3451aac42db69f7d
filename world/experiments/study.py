"""``rac study``: the documented default fault experiment (lockstep backend).

The question: how much loss and clock skew can Algorithm 2's flooding and Algorithm 1's n T wait take
before the proof's guarantees break, and what does it cost the coverage and the learned function?

Every sweep runs the default scenario with a 10 x 10 basis on a 100 x 100 grid (the flooding does not
depend on m; this keeps 300+ runs within half an hour on two cores). Network faults act until 25 s,
through partition and exploration; liveness is judged in the fault-free tail after that.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.config import load_scenario
from protocol.scenario import Scenario
from world.experiments.sweeps import Axis, run_sweep, write_sweep

STUDY_SCENARIO = [
    "basis.per_side=10",
    "integration.resolution=100",
    "truth.metrics_interval=1.0",
    "faults.active_until=25.0",
]


@dataclass(frozen=True)
class Sweep:
    name: str
    axes: tuple[Axis, ...]
    fixed: tuple[str, ...] = ()  # overrides for every point of this sweep

    def scenario(self, base: list[str]) -> Scenario:
        return load_scenario(None, [*base, *self.fixed])


LOSS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
SWEEPS = (
    Sweep("loss-bernoulli", (Axis("faults.loss_rate", LOSS),), ("faults.loss=bernoulli",)),
    Sweep("loss-bursty", (Axis("faults.loss_rate", LOSS),), ("faults.loss=gilbert", "faults.burst_length=4")),
    # skew against the slot guard: slots of T/n = 50 ms, broadcasts mid-slot, radios busy 5 ms per broadcast
    Sweep("clock-offset", (Axis("clocks.offset_max", (0.0, 0.02, 0.04, 0.06, 0.08, 0.1)),), ("faults.airtime=0.005",)),
    Sweep("clock-drift", (Axis("clocks.drift_ppm_max", (0.0, 50.0, 100.0, 150.0, 200.0)),), ("faults.airtime=0.005",)),
    Sweep("partition", (Axis("faults.partitions", ((), ({"kind": "bisection", "start": 1.0, "end": 6.0},))),)),
    Sweep("crash", (Axis("faults.processes", ((), ({"kind": "crash", "robot": 3, "at": 4.0, "duration": 0.0},))),)),
)


def run_study(out: Path, *, seeds: list[int], workers: int, scheduler: Any = None) -> dict:
    """Every sweep of ``SWEEPS``, locally or on the Dask cluster at ``scheduler``."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results = {}
    total = retried = 0
    for sweep in SWEEPS:
        print(f"study: {sweep.name} ({len(seeds)} seeds per point)", file=sys.stderr, flush=True)
        stats: dict[str, int] = {}
        rows = run_sweep(
            sweep.scenario(STUDY_SCENARIO), list(sweep.axes), seeds, workers=workers, scheduler=scheduler, stats=stats
        )
        total += len(rows)
        retried += stats["retried"]
        n = sweep.scenario(STUDY_SCENARIO).robots.count
        results[sweep.name] = write_sweep(out, sweep.name, rows, [a.key for a in sweep.axes], n_periods=n)
    elapsed = time.perf_counter() - started
    md = [f"# Fault study: {total} lockstep runs in {elapsed / 60:.1f} min", ""]
    for name, r in results.items():
        md += [f"## {name}", "", r["table"], ""]
    (out / "study.md").write_text("\n".join(md))
    (out / "study.json").write_text(json.dumps({"runs": total, "minutes": elapsed / 60, "sweeps": list(results)}))
    return {"runs": total, "seconds": elapsed, "results": results, "retried": retried}
