"""``rac sweep``: a grid of fault parameters times seeds, each run checked, aggregated with confidence.

Runs go to the lockstep backend (deterministic, in a pool of spawned workers, one per core) or to real
processes (one run at a time: a run already uses every core). Every run's verdicts and figures are
kept; a grid point's P(valid) per property comes with a Wilson 95% interval.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import multiprocessing
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.config import Scenario, parse_override, replace_in, scenario_from_dict, scenario_to_dict
from protocol.errors import ConfigError
from world.experiments.compare import jsonable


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


def flood_miss_probability(p: float, n_periods: int, hops: int) -> float:
    """Independent loss p per broadcast: the chance a flood has not crossed ``hops`` hops after ``n_periods``
    periods, each period advancing it one hop when its broadcast gets through: P(Bin(k, 1 - p) < D)."""
    from scipy.stats import binom

    return float(binom.cdf(hops - 1, n_periods, 1 - p))


def graph_diameter(adj: dict[int, tuple[int, ...]]) -> int:
    best = 0
    for s in adj:
        seen, frontier, depth = {s}, [s], 0
        while frontier:
            nxt = [w for v in frontier for w in adj.get(v, ()) if w not in seen]
            seen.update(nxt)
            frontier = list(dict.fromkeys(nxt))
            if frontier:
                depth += 1
        best = max(best, depth)
    return best


# ----------------------------------------------------------------------------- one run


def run_point(table: dict, overrides: dict[str, Any], seed: int, backend: str, logs_dir: str) -> dict:
    """One run of a grid point (in a worker): its verdicts and figures, as a flat row."""
    from world.analysis.checkers import check_trace
    from world.analysis.checkers import flood_latencies
    from world.analysis.legacy_trace import trace_from_lockstep, trace_from_log
    from world.sim.truth import compute_truth

    scenario = replace_in(scenario_from_dict(table), **{**overrides, "run.seed": seed})
    truth = compute_truth(scenario)
    started = time.perf_counter()
    if backend == "lockstep":
        from world.sim.lockstep import run_lockstep

        result = run_lockstep(scenario, truth)
        trace = trace_from_lockstep(result, truth)
    else:
        from world.nodes.launcher import Launcher
        from world.analysis.runlog import read_run

        report = Launcher(scenario, logs_dir=Path(logs_dir), progress=None).run()
        if report.log_path is None:
            return {"seed": seed, **overrides, "error": f"no log ({report.outcome})"}
        trace = trace_from_log(read_run(report.log_path))
    wall = time.perf_counter() - started
    verdicts = check_trace(trace)
    last, latencies = flood_latencies(trace)
    hops = None
    if last is not None:
        tick = int(round(last / scenario.run.dt))
        adj = {i: trace.neighbours.get((i, tick), ()) for i in range(scenario.robots.count)}
        hops = graph_diameter(adj) if all(adj.values()) else None
    alive = trace.alive[-1] if len(trace.alive) else np.ones(scenario.robots.count, bool)
    row = {"seed": seed, **overrides, "wall_s": wall, "end_time": trace.end_time,
           "cost": float(trace.cost[-1]) if len(trace.cost) else math.nan,
           "cost_ratio_kmeans": float(trace.cost[-1] / truth.kmeans_cost) if len(trace.cost) else math.nan,
           "consensus": float(trace.consensus[-1]) if len(trace.consensus) else math.nan,
           "max_flood_latency": max(latencies.values()) if latencies else math.nan,
           "diameter": hops, "n_T": scenario.robots.count * scenario.control.tdma_period}
    if backend == "lockstep":
        errors = result.final.errors["l2"][alive]
        row["l2"] = float(np.nanmean(errors)) if np.isfinite(errors).any() else math.nan
        decisions = result.faults
    else:
        row["l2"] = math.nan
        decisions = []
    row["messages_faulted"] = len(decisions)
    row["messages_lost"] = sum(1 for d in decisions if not d["delays"])
    for v in verdicts:
        row[f"check:{v.name}"] = v.status
    return row


# ----------------------------------------------------------------------------- the sweep


def _progress(done: int, total: int, started: float) -> None:
    width = 30
    filled = int(width * done / total) if total else width
    elapsed = time.perf_counter() - started
    eta = elapsed / done * (total - done) if done else math.nan
    sys.stderr.write(f"\r[{'#' * filled}{'-' * (width - filled)}] {done}/{total} runs, {elapsed:.0f} s"
                     + (f", about {eta:.0f} s left " if done and done < total else " "))
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


def run_sweep(scenario: Scenario, axes: list[Axis], seeds: list[int], *, backend: str = "lockstep",
              workers: int = 2, logs_dir: Path = Path("logs"), show_progress: bool = True,
              extra_points: list[dict[str, Any]] | None = None) -> list[dict]:
    from world.sim.truth import compute_truth

    points = grid(axes) if axes else [{}]
    points += extra_points or []
    for point in points:  # validate every point before spending any time, and fill the truth cache
        compute_truth(replace_in(scenario, **point))
    jobs = [(point, seed) for point in points for seed in seeds]
    table = scenario_to_dict(scenario)
    rows: list[dict] = []
    started = time.perf_counter()
    if show_progress:
        _progress(0, len(jobs), started)
    if backend == "processes" or workers <= 1:
        for point, seed in jobs:
            rows.append(run_point(table, point, seed, backend, str(logs_dir)))
            if show_progress:
                _progress(len(rows), len(jobs), started)
        return rows
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_point, table, point, seed, backend, str(logs_dir)) for point, seed in jobs]
        for future in as_completed(futures):
            rows.append(future.result())
            if show_progress:
                _progress(len(rows), len(jobs), started)
    return sorted(rows, key=lambda r: (tuple(_order(r.get(a.key)) for a in axes), r["seed"]))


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
            s[c] = {"valid": valid, "decided": len(decided), "unknown": len(members) - len(decided),
                    "p": valid / len(decided) if decided else math.nan, "lo": lo, "hi": hi}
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
    (out / f"{name}.json").write_text(json.dumps(jsonable({"runs": rows, "summary": summary}), indent=1))
    table = markdown(summary, keys)
    (out / f"{name}.md").write_text(f"# {name}\n\n{table}\n")
    paths = {"csv": out / f"{name}.csv", "json": out / f"{name}.json", "md": out / f"{name}.md"}
    paths.update(_figures(out, name, rows, summary, keys, n_periods=n_periods))
    return {"summary": summary, "table": table, "paths": paths}


def _figures(out: Path, name: str, rows: list[dict], summary: list[dict], keys: list[str], *,
             n_periods: int | None) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: dict[str, Path] = {}
    checks = sorted({k for s in summary for k in s if k.startswith("check:")})
    if not keys or not checks:
        return paths
    numeric = [k for k in keys if all(isinstance(s[k], (int, float)) and not isinstance(s[k], bool) for s in summary)]
    if len(keys) == 2:  # a heat map per property
        xs = sorted({s[keys[0]] for s in summary})
        ys = sorted({s[keys[1]] for s in summary})
        cols = 4
        rows_n = math.ceil(len(checks) / cols)
        fig, axes = plt.subplots(rows_n, cols, figsize=(3.4 * cols, 2.9 * rows_n), constrained_layout=True)
        for ax, c in zip(np.atleast_1d(axes).ravel(), checks):
            img = np.full((len(ys), len(xs)), np.nan)
            for s in summary:
                img[ys.index(s[keys[1]]), xs.index(s[keys[0]])] = s[c]["p"]
            im = ax.imshow(img, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
            ax.set_xticks(range(len(xs)), [str(x) for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [str(y) for y in ys], fontsize=7)
            ax.set_title(c.removeprefix("check:"), fontsize=9)
        for ax in np.atleast_1d(axes).ravel()[len(checks):]:
            ax.axis("off")
        fig.colorbar(im, ax=np.atleast_1d(axes).ravel().tolist(), shrink=0.6, label="P(valid)")
        fig.suptitle(f"{name}: P(valid) over {keys[0]} (x) and {keys[1]} (y)", fontsize=10)
        paths["heatmap"] = out / f"{name}_pvalid.png"
        fig.savefig(paths["heatmap"], dpi=100)
        plt.close(fig)
    elif len(numeric) == 1:  # one axis: P(valid) with intervals, the flood against n T, and the figures
        key = numeric[0]
        order = sorted(summary, key=lambda s: s[key])
        x = np.array([s[key] for s in order], dtype=float)
        fig, (a1, a2, a3, a4) = plt.subplots(1, 4, figsize=(18, 3.8), constrained_layout=True)
        for c in checks:
            p = np.array([s[c]["p"] for s in order])
            if np.all(p == 1) or np.all(np.isnan(p)):
                continue
            a1.plot(x, p, marker="o", label=c.removeprefix("check:"))
            a1.fill_between(x, [s[c]["lo"] for s in order], [s[c]["hi"] for s in order], alpha=0.15)
        a1.set_title("properties that did not always hold", fontsize=9)
        a1.set_xlabel(key)
        a1.set_ylabel("P(valid), Wilson 95%")
        a1.set_ylim(-0.02, 1.02)
        if a1.lines:
            a1.legend(fontsize=7)
        flood = "check:flood-latency"
        if flood in order[0]:
            a2.plot(x, [1 - s[flood]["p"] for s in order], marker="o", label="measured P(flood misses n T)")
            a2.fill_between(x, [1 - s[flood]["hi"] for s in order], [1 - s[flood]["lo"] for s in order], alpha=0.15)
            hops = [r["diameter"] for r in rows if r.get("diameter")]
            if key == "faults.loss_rate" and n_periods is not None and hops:
                d = int(np.median(hops))
                gx = np.linspace(0.0, max(float(x.max()), 0.01), 100)
                a2.plot(gx, [flood_miss_probability(p, n_periods, d) for p in gx], "k--",
                        label=f"analytic, independent loss: P(Bin({n_periods}, 1-p) < D = {d})")
            a2.set_ylim(-0.02, 1.02)
            a2.set_xlabel(key)
            a2.set_ylabel("P(miss)")
            a2.legend(fontsize=7, loc="upper left")
            twin = a2.twinx()
            twin.plot(x, [s["max_flood_latency"] for s in order], color="tab:red", marker="s", lw=0.8)
            twin.set_ylabel("largest flood latency, mean of runs (s)", color="tab:red", fontsize=8)
            a2.set_title(f"the flood against the n T = {order[0].get('n_T')} s wait", fontsize=9)
        a3.plot(x, [s["cost_ratio_kmeans"] for s in order], marker="o")
        a3.set_xlabel(key)
        a3.set_ylabel("final cost / k-means optimum")
        a4.plot(x, [s["l2"] for s in order], marker="o")
        a4.set_xlabel(key)
        a4.set_ylabel("L2(phi_hat - phi)")
        fig.suptitle(name, fontsize=10)
        paths["curves"] = out / f"{name}_curves.png"
        fig.savefig(paths["curves"], dpi=100)
        plt.close(fig)
    return paths
