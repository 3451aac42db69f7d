"""``rac study scale``: how the algorithm's times grow with the number of robots n (lockstep backend).

Each (n, seed, variant) is one lockstep run of the default scenario, capped at a duration that grows with
n, in a pool of spawned workers. A run's time to converge is cut into the parts of Algorithm 1 it goes
through, along the critical path:

- partition: from 0 until the last robot reaches its centres' mean (mode explore);
- flood: from then until the last robot has heard all-explore and planned its tour (Algorithm 2);
- wait: the n T every robot waits after planning;
- tours: from the last robot's tour start until every robot covers;
- settle: from all-cover until convergence (positions at the estimated centroids and parameter
  consensus, held for ``run.convergence.hold``).

Variants: ``default`` (the paper); ``perimeter``, the optional remedy (``estimator.consensus_weights =
perimeter``: eq 9's l_ij divided by the robot's shared perimeter); and ``zeta``, the paper's own consensus
gain raised as the cells shrink, zeta sqrt(n / 10) (equal to the default at n = 10).
"""

from __future__ import annotations

import csv
import math
import multiprocessing
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from protocol.config import replace_in, scenario_from_dict, scenario_to_dict
from protocol.scenario import Scenario
from protocol.wire import dumps

SCALE_SCENARIO = ["truth.metrics_interval=1.0"]  # the spread over time at 1 s is ample for runs of minutes
PHASES = ("partition", "stopped", "wait", "tour", "cover")
SEGMENTS = ("partition", "flood", "wait", "tours", "settle")
CHECKED = ("reach-cover", "stopped-at-tour", "tours-cover-centres", "flood-latency", "lyapunov", "cost-monotone")


@dataclass(frozen=True)
class Variant:
    name: str
    text: str
    overrides: Callable[[Scenario], dict[str, Any]]  # the keys it sets, given the scenario at its n


VARIANTS = {
    v.name: v
    for v in (
        Variant("default", "the paper: l_ij weights, zeta as configured", lambda s: {}),
        Variant(
            "perimeter",
            "remedy: l_ij / sum_k l_ik (estimator.consensus_weights = perimeter)",
            lambda s: {"estimator.consensus_weights": "perimeter"},
        ),
        Variant(
            "zeta",
            "the paper's gain raised with n: zeta sqrt(n / 10)",
            lambda s: {"estimator.zeta": s.estimator.zeta * math.sqrt(s.robots.count / 10)},
        ),
    )
}


def duration_cap(n: int, *, base: float, per_robot: float) -> float:
    """The time limit of a run of n robots (simulated s)."""
    return base + per_robot * n


# ----------------------------------------------------------------------------- one run, as a row


def phase_starts(intervals: list[tuple[float, float, str]]) -> dict[str, float]:
    """When a robot first entered each phase of Algorithm 1, from its (start, end, phase) intervals (a phase
    left on the step it was entered is there too, empty)."""
    starts: dict[str, float] = {}
    for start, _, phase in intervals:
        if phase in PHASES:
            starts.setdefault(phase, start)
    return starts


def critical_path(starts: list[dict[str, float]], *, n_T: float, end: float, converged: bool) -> dict[str, float]:
    """The time to converge cut into SEGMENTS (NaN where a phase was never reached); they add up to the
    time to converge, or to the run's end when it did not converge."""

    def latest(phase: str) -> float:
        values = [s.get(phase, math.nan) for s in starts]
        return max(values) if values and all(math.isfinite(v) for v in values) else math.nan

    all_explore, last_plan, last_tour, all_cover = latest("stopped"), latest("wait"), latest("tour"), latest("cover")
    return {
        "t_all_explore": all_explore,
        "t_last_plan": last_plan,
        "t_last_tour_start": last_tour,
        "t_all_cover": all_cover,
        "t_converge": end if converged else math.nan,
        "partition": all_explore,
        "flood": last_plan - all_explore,
        "wait": last_tour - last_plan,
        "tours": all_cover - last_tour,
        "settle": end - all_cover,
        "n_T": n_T,
    }


def first_below(t: np.ndarray, values: np.ndarray, tol: float, *, after: float) -> float:
    """The first sample time at or after ``after`` from which ``values`` stay below ``tol`` (NaN if none)."""
    ok = (t >= after - 1e-9) & np.isfinite(values) & (values < tol)
    bad = np.flatnonzero((t >= after - 1e-9) & ~ok)
    tail = np.flatnonzero(ok & (np.arange(len(t)) > (bad[-1] if bad.size else -1)))
    return float(t[tail[0]]) if tail.size else math.nan


_DECAYING = 1e-6  # a fitted rate (1/s) slower than this is no decay at all


def extrapolated_time(t: np.ndarray, spread: np.ndarray, tol: float, *, after: float) -> float:
    """When the spread would fall below ``tol``, from an exponential fitted to the last half of its samples
    after ``after`` (NaN when it is not decaying). Already below: the time it got there."""
    keep = (t >= after) & np.isfinite(spread) & (spread > 0)
    t, s = t[keep], spread[keep]
    if t.size < 4:
        return math.nan
    if s[-1] < tol:
        return first_below(t, s, tol, after=after)
    half = t.size // 2
    rate, intercept = np.polyfit(t[half:], np.log(s[half:]), 1)
    return float((math.log(tol) - intercept) / rate) if rate < -_DECAYING else math.nan


def hop_diameter(run, t: float | None) -> float:
    """Hops across the communication graph at true time ``t`` (NaN when unknown or not connected): each
    period of Algorithm 2 carries a flood at least one hop, so the flood latency is at most this times T."""
    from world.experiments.sweeps import graph_diameter

    if t is None:
        return math.nan
    tick = int(round(t / run.scenario.run.dt))
    adj = {i: run.neighbours_at(i, tick) for i in range(run.n)}
    if not all(adj.values()):
        return math.nan
    hops = graph_diameter(adj)
    return math.nan if hops is None else float(hops)


def scale_row(run, result, *, kmeans_cost: float) -> dict[str, Any]:
    """One run's figures: the critical path, settle times, cost, L2, flood latencies, verdicts and the
    consensus spread over time. ``run`` is its RunLog, ``result`` its RunResult."""
    from world.analysis.checkers import flood_latencies, run_checks

    s = run.scenario
    n, tol = s.robots.count, s.run.convergence
    n_T = n * s.control.tdma_period
    row: dict[str, Any] = {
        "n": n,
        "seed": s.run.seed,
        "converged": bool(result.converged),
        "end": result.end_time,
        "duration": s.run.duration,
    }
    row.update(
        critical_path(
            [phase_starts(run.phase_intervals(i)) for i in range(n)],
            n_T=n_T,
            end=result.end_time,
            converged=result.converged,
        )
    )
    tr = run.truth_series
    after = row["t_all_cover"] if math.isfinite(row["t_all_cover"]) else math.inf
    known = tr.alive & np.isfinite(tr.centroid_error)
    centroid = np.where(known.any(axis=1), np.max(np.where(known, tr.centroid_error, -np.inf), axis=1), np.nan)
    row["t_positions"] = first_below(tr.t, centroid, tol.position_tol, after=after)
    row["t_consensus"] = first_below(tr.t, tr.consensus, tol.consensus_tol, after=after)
    row["t_converge_extrapolated"] = (
        row["t_converge"] if result.converged else extrapolated_time(tr.t, tr.consensus, tol.consensus_tol, after=after)
    )
    last, latencies, _ = flood_latencies(run)
    row["flood_latency_max"] = max(latencies.values()) if latencies else math.nan
    row["hops"] = hop_diameter(run, last)
    final = run.last_truth
    l2 = final.errors.l2[final.alive] if final is not None else np.zeros(0)
    l2 = l2[np.isfinite(l2)]
    row["cost_ratio_kmeans"] = float(tr.cost[-1] / kmeans_cost) if len(tr.cost) and kmeans_cost > 0 else math.nan
    row["l2"] = float(l2.mean()) if l2.size else math.nan
    row["spread_end"] = float(tr.consensus[-1]) if len(tr.consensus) else math.nan
    for v in run_checks(run, only=list(CHECKED)):
        row[f"check:{v.name}"] = v.status
    row["spread_t"] = [float(x) for x in tr.t]
    row["spread"] = [float(x) for x in tr.consensus]
    return row


def run_case(table: dict, n: int, seed: int, variant: str, duration: float) -> dict[str, Any]:
    """One lockstep run of the study (in a worker), as a row."""
    from world.experiments.runs import lockstep_run
    from world.sim.truth import compute_truth

    scenario = replace_in(scenario_from_dict(table), **{"robots.count": n, "run.seed": seed, "run.duration": duration})
    scenario = replace_in(scenario, **VARIANTS[variant].overrides(scenario))
    truth = compute_truth(scenario)
    started, cpu = time.perf_counter(), time.process_time()
    result, run = lockstep_run(scenario, truth)
    row = {
        "variant": variant,
        **scale_row(run, result, kmeans_cost=truth.kmeans_cost),
        "zeta": scenario.estimator.zeta,
        "consensus_weights": scenario.estimator.consensus_weights,
    }
    row["wall_s"], row["cpu_s"] = time.perf_counter() - started, time.process_time() - cpu
    return row


# ----------------------------------------------------------------------------- the study


def run_scale(
    scenario: Scenario,
    *,
    robots: list[int],
    seeds: list[int],
    variants: list[str],
    workers: int,
    cap_base: float,
    cap_per_robot: float,
    show_progress: bool = True,
) -> list[dict[str, Any]]:
    """Every (n, seed, variant), the largest n first (they take longest), ``workers`` at a time."""
    from world.sim.truth import compute_truth

    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise ValueError(f"variants: expected names among {', '.join(VARIANTS)}, got {', '.join(unknown)}")
    for n in robots:  # the LP and k-means once per n, in the cache, before the workers need them
        compute_truth(replace_in(scenario, **{"robots.count": n}))
    table = scenario_to_dict(scenario)
    jobs = [
        (n, seed, v, duration_cap(n, base=cap_base, per_robot=cap_per_robot))
        for n in sorted(robots, reverse=True)
        for v in variants
        for seed in seeds
    ]
    rows: list[dict[str, Any]] = []
    with tqdm(total=len(jobs), unit="run", disable=not show_progress, desc="scale") as bar:
        if workers <= 1:
            for job in jobs:
                rows.append(run_case(table, *job))
                bar.update()
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                for future in as_completed([pool.submit(run_case, table, *job) for job in jobs]):
                    rows.append(future.result())
                    bar.update()
    order = {v: k for k, v in enumerate(variants)}
    return sorted(rows, key=lambda r: (r["n"], order[r["variant"]], r["seed"]))


def _mean(values: list[float]) -> float:
    finite = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


SUMMED = (
    "t_all_explore",
    "t_all_cover",
    "t_positions",
    "t_consensus",
    "t_converge_extrapolated",
    "flood_latency_max",
    "hops",
    "n_T",
    "cost_ratio_kmeans",
    "l2",
    "spread_end",
    "wall_s",
    "cpu_s",
    *SEGMENTS,
)


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (variant, n): runs, how many converged, the mean time to converge of those that did, and the
    mean of every other figure over all runs."""
    groups: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["variant"], r["n"])].append(r)
    out = []
    for (variant, n), members in groups.items():
        s: dict[str, Any] = {
            "variant": variant,
            "n": n,
            "runs": len(members),
            "converged": sum(1 for m in members if m["converged"]),
            "duration": max(m["duration"] for m in members),
            "t_converge": _mean([m["t_converge"] for m in members]),
        }
        s.update({k: _mean([m[k] for m in members]) for k in SUMMED})
        checks = sorted({k for m in members for k in m if k.startswith("check:")})
        for c in checks:  # e.g. 2t/0f/0u
            s[c] = "/".join(f"{sum(1 for m in members if m.get(c) == v)}{v[0]}" for v in ("true", "false", "unknown"))
        out.append(s)
    return sorted(out, key=lambda s: (s["n"], list(VARIANTS).index(s["variant"])))


def write_scale(out: Path, rows: list[dict[str, Any]], *, minutes: float) -> dict[str, Any]:
    """scale.json (every run, its spread over time too), scale.csv (every run's figures), scale.md (the
    tables) and scale.png (the figure)."""
    from world.experiments.scale_figures import scale_figure, tables

    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    columns = [k for k in rows[0] if k not in ("spread_t", "spread")] if rows else []
    columns += sorted({k for r in rows for k in r} - set(columns) - {"spread_t", "spread"})
    with (out / "scale.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "scale.json").write_text(
        dumps(
            {
                "minutes": minutes,
                "variants": {k: v.text for k, v in VARIANTS.items()},
                "runs": rows,
                "summary": summary,
            },
            indent=1,
        )
    )
    text = tables(summary)
    (out / "scale.md").write_text(f"# Scale study: {len(rows)} lockstep runs in {minutes:.1f} min\n\n{text}\n")
    paths = {
        "json": out / "scale.json",
        "csv": out / "scale.csv",
        "md": out / "scale.md",
        "figure": scale_figure(out / "scale.png", rows, summary),
    }
    return {"summary": summary, "table": text, "paths": paths}
