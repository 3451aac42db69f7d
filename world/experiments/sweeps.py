"""``rac sweep``: a grid of fault parameters times seeds, each run checked, aggregated with confidence.

Runs go to the lockstep backend (deterministic, in a pool of spawned workers, one per core) or to real
processes (as many runs at once as the cores allow, each with its own router and run id). Either can run
on a Dask distributed cluster instead (``scheduler``, see ``world.experiments.distributed``): every point
is the same function wherever it runs, so lockstep rows are identical to the local backend's, and points
lost with a dead worker are run again and counted. Every run's verdicts and figures are kept; a grid
point's P(valid) per property comes with a Wilson 95% interval. Progress is a tqdm bar.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from tqdm import tqdm

from protocol.config import parse_override, replace_in, scenario_from_dict, scenario_to_dict
from protocol.errors import ConfigError
from protocol.scenario import Scenario
from protocol.wire import dumps


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[Any, ...]


def parse_axis(text: str) -> Axis:
    """``faults.loss_rate=0,0.1,0.2``: a key and the values it takes (each read as TOML, else a string)."""
    key, raw = parse_override(text)
    if not isinstance(raw, str):
        raw = str(raw)
    values = tuple(parse_override(f"v={part.strip()}")[1] for part in raw.split(",") if part.strip())
    if not values:
        raise ConfigError(key, "at least one value, comma-separated", raw)
    return Axis(key=key, values=values)


def grid(axes: list[Axis]) -> list[dict[str, Any]]:
    return [dict(zip([a.key for a in axes], combo)) for combo in itertools.product(*(a.values for a in axes))]


def wilson(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def graph_diameter(adj: dict[int, tuple[int, ...]]) -> int | None:
    """Hops across an undirected graph (None when it is not connected), by scipy's shortest paths."""
    nodes = sorted(adj)
    if not nodes:
        return 0
    index = {v: k for k, v in enumerate(nodes)}
    rows, cols = zip(*[(index[v], index[w]) for v in nodes for w in adj[v] if w in index]) or ((), ())
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(nodes), len(nodes)))
    hops = shortest_path(graph, directed=False, unweighted=True)
    return None if np.isinf(hops).any() else int(hops.max())


# ----------------------------------------------------------------------------- one run


def run_point(table: dict, overrides: dict[str, Any], seed: int, backend: str, logs_dir: str) -> dict:
    """One run of a grid point (in a worker): its verdicts and figures, as a flat row."""
    from world.analysis.checkers import flood_latencies, run_checks
    from world.sim.truth import compute_truth

    scenario = replace_in(scenario_from_dict(table), **{**overrides, "run.seed": seed})
    truth = compute_truth(scenario)
    started = time.perf_counter()
    digest = None
    if backend == "lockstep":
        from world.experiments.runs import lockstep_run

        result, run = lockstep_run(scenario, truth)
        digest = result_digest(result)
    else:
        from world.analysis.runlog import read_run
        from world.nodes.launcher import Launcher

        report = Launcher(scenario, logs_dir=Path(logs_dir), progress=None).run()
        if report.log_path is None:
            return {"seed": seed, **overrides, "run_id": report.run_id, "error": f"no log ({report.outcome})"}
        run = read_run(report.log_path)
    wall = time.perf_counter() - started
    verdicts = run_checks(run)
    last, latencies, _ = flood_latencies(run)
    hops = None
    if last is not None:
        tick = int(round(last / scenario.run.dt))
        adj = {i: run.neighbours_at(i, tick) or () for i in range(scenario.robots.count)}
        hops = graph_diameter(adj) if all(adj.values()) else None
    tr = run.truth_series
    final = run.last_truth
    l2 = final.errors.l2[final.alive] if final is not None else np.zeros(0)
    l2 = l2[np.isfinite(l2)]
    row = {
        "seed": seed,
        **overrides,
        "wall_s": wall,
        "end_time": run.end_time,
        "cost": float(tr.cost[-1]) if len(tr.cost) else math.nan,
        "cost_ratio_kmeans": float(tr.cost[-1] / truth.kmeans_cost) if len(tr.cost) else math.nan,
        "consensus": float(tr.consensus[-1]) if len(tr.consensus) else math.nan,
        "l2": float(l2.mean()) if l2.size else math.nan,
        "max_flood_latency": max(latencies.values()) if latencies else math.nan,
        "diameter": hops,
        "n_T": scenario.robots.count * scenario.control.tdma_period,
        "messages_faulted": len(run.fault_table),
        "messages_lost": int(run.fault_table.lost.sum()),
    }
    if digest is not None:
        row["digest"] = digest
    if backend != "lockstep":
        row["run_id"] = report.run_id
    for v in verdicts:
        row[f"check:{v.name}"] = v.status
    return row


def result_digest(result) -> str:
    """SHA-256 of a lockstep run's outcome: every tick's true positions, the truth samples' cost and
    consensus, the tours and the end time (equal digests: the same run, bit for bit)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(result.trajectory, dtype="<f8").tobytes())
    h.update(np.asarray([[s.t, s.cost, s.consensus] for s in result.samples], dtype="<f8").tobytes())
    h.update(json.dumps({str(k): v for k, v in sorted(result.tours.items())}).encode())
    h.update(repr(float(result.end_time)).encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- the sweep

CORES_PER_ROBOT = 0.1  # measured: a robot process at real time takes 9.5% of a core (rac bench processes)
CORES_PER_RUN = 0.35  # the world, the recorder and the router of a run


def points_at_once(scenario: Scenario, *, cores: int, limit: int) -> int:
    """How many process-backend runs fit on ``cores`` at once (at least one, at most ``limit``)."""
    need = (scenario.robots.count * CORES_PER_ROBOT + CORES_PER_RUN) * scenario.network.speedup
    return max(1, min(limit, int(cores // need)))


def run_sweep(
    scenario: Scenario,
    axes: list[Axis],
    seeds: list[int],
    *,
    backend: str = "lockstep",
    workers: int = 2,
    logs_dir: Path = Path("logs"),
    show_progress: bool = True,
    extra_points: list[dict[str, Any]] | None = None,
    scheduler: Any = None,  # a Scheduler, or its address
    stats: dict[str, int] | None = None,
    on_row: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Every grid point times every seed, each run checked. ``scheduler``: run the points on that Dask
    cluster. ``stats`` (if given) receives ``runs`` and ``retried`` (points run again after a worker
    died); ``on_row`` sees every row as it arrives."""
    from world.sim.truth import compute_truth

    points = grid(axes) if axes else [{}]
    points += extra_points or []
    for point in points:  # validate every point before spending any time, and fill the truth cache
        compute_truth(replace_in(scenario, **point))
    table = scenario_to_dict(scenario)
    jobs = [(table, point, seed, backend, str(logs_dir)) for point in points for seed in seeds]
    rows: list[dict] = []
    retried = 0
    with tqdm(total=len(jobs), unit="run", disable=not show_progress, desc="sweep") as bar:

        def arrived(row: dict) -> None:
            bar.update()
            if on_row is not None:
                on_row(row)

        if scheduler is not None:
            from world.experiments.distributed import Scheduler, dask_client, run_on_dask

            spec = Scheduler(scheduler) if isinstance(scheduler, str) else scheduler
            with dask_client(spec) as client:
                rows, retried = run_on_dask(
                    client, run_point, jobs, on_row=arrived, point_timeout_s=spec.point_timeout_s
                )
            if retried:
                bar.set_postfix_str(f"{retried} re-run after a worker died")
        else:
            at_once = (
                workers if backend == "lockstep" else points_at_once(scenario, cores=os.cpu_count() or 1, limit=workers)
            )
            rows = _run_local(jobs, at_once, backend, arrived)
    if stats is not None:
        stats.update(runs=len(rows), retried=retried)
    return sorted(rows, key=lambda r: (tuple(_order(r.get(a.key)) for a in axes), r["seed"]))


def _run_local(jobs: list[tuple], at_once: int, backend: str, arrived: Callable[[dict], None]) -> list[dict]:
    """Lockstep points in a pool of spawned processes; process-backend points in threads (each thread
    launches a whole run of OS processes, on its own router with its own run id)."""
    rows = []
    if at_once <= 1:
        for job in jobs:
            rows.append(run_point(*job))
            arrived(rows[-1])
        return rows
    pool: Executor = (
        ProcessPoolExecutor(max_workers=at_once, mp_context=multiprocessing.get_context("spawn"))
        if backend == "lockstep"
        else ThreadPoolExecutor(max_workers=at_once)
    )
    with pool:
        for future in as_completed([pool.submit(run_point, *job) for job in jobs]):
            rows.append(future.result())
            arrived(rows[-1])
    return rows


def label(value: Any) -> Any:
    """A grid value as a hashable, printable label: scalars as they are, tables and lists as compact text."""
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)) and not value:
        return "none"
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _order(value: Any) -> tuple:
    """Sort key: numbers by value, before anything else by its label; the fault-free baseline first."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (0, float(value), "")
    text = str(label(value))
    return (1, 0.0 if text == "none" else 1.0, text)


def summarize(rows: list[dict], keys: list[str]) -> list[dict]:
    """Per grid point: runs, P(valid) with Wilson 95% interval per property, and mean figures."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[tuple(label(r.get(k)) for k in keys)].append(r)
    checks = sorted({k for r in rows for k in r if k.startswith("check:")})
    out = []
    for point, members in groups.items():
        s: dict[str, Any] = dict(zip(keys, point))
        s["runs"] = len(members)
        for c in checks:
            decided = [m[c] for m in members if m.get(c) in ("true", "false")]
            valid = sum(1 for d in decided if d == "true")
            lo, hi = wilson(valid, len(decided))
            s[c] = {
                "valid": valid,
                "decided": len(decided),
                "unknown": len(members) - len(decided),
                "p": valid / len(decided) if decided else math.nan,
                "lo": lo,
                "hi": hi,
            }
        s["n_T"] = members[0].get("n_T")
        for figure in ("cost_ratio_kmeans", "l2", "end_time", "max_flood_latency", "messages_lost"):
            vals = [m[figure] for m in members if isinstance(m.get(figure), (int, float)) and math.isfinite(m[figure])]
            s[figure] = float(np.mean(vals)) if vals else math.nan
        out.append(s)
    return sorted(out, key=lambda s: tuple(_order(s[k]) for k in keys))


def markdown(summary: list[dict], keys: list[str]) -> str:
    checks = sorted({k for s in summary for k in s if k.startswith("check:")})
    head = [*keys, "runs", *[c.removeprefix("check:") for c in checks], "cost/k-means", "L2", "flood latency (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary:
        cells = [str(s[k]) for k in keys] + [str(s["runs"])]
        for c in checks:
            v = s[c]
            cells.append("n/a" if not v["decided"] else f"{v['p']:.2f} [{v['lo']:.2f}, {v['hi']:.2f}]")
        cells += [f"{s['cost_ratio_kmeans']:.3f}", f"{s['l2']:.4f}", f"{s['max_flood_latency']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_sweep(out: Path, name: str, rows: list[dict], keys: list[str], *, n_periods: int | None = None) -> dict:
    """CSV and JSON of every run, a markdown table, heatmaps of P(valid), and figure curves."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows, keys)
    columns = sorted({k for r in rows for k in r}, key=lambda k: (k.startswith("check:"), k))
    with (out / f"{name}.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: label(r.get(k, "")) for k in columns})
    (out / f"{name}.json").write_text(dumps({"runs": rows, "summary": summary}, indent=1))
    table = markdown(summary, keys)
    (out / f"{name}.md").write_text(f"# {name}\n\n{table}\n")
    paths = {"csv": out / f"{name}.csv", "json": out / f"{name}.json", "md": out / f"{name}.md"}
    from world.experiments.sweep_figures import sweep_figures  # matplotlib and scipy.stats: not for point workers

    paths.update(sweep_figures(out, name, rows, summary, keys, n_periods=n_periods))
    return {"summary": summary, "table": table, "paths": paths}
