"""The paper's comparison: robust, standard and clairvoyant on one scenario over several seeds, and beside
them any other algorithm (``--algorithms robust,gp``: a plugin, or a robust dead-zone variant).

Runs go to a pool of spawned worker processes (one per core by default); the slow ground truth (LP,
k-means) is computed once up front and read from the on-disk cache by the workers. Each run also measures
what it costs (``RunOutcome.costs``: CPU per control step, bytes each robot sends), kept out of the paper's
metrics: those are the same for the same scenario, the costs are this machine's.
"""

from __future__ import annotations

import csv
import logging
import math
import multiprocessing
import statistics
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.plugins import algorithm_of
from protocol.config import replace_in, scenario_from_dict, scenario_to_dict, with_algorithm
from protocol.scenario import Scenario
from protocol.wire import dumps, encode
from world.sim.bound import bound_verdict, largest_param_error
from world.sim.lockstep import run_lockstep, summary
from world.sim.topology import voronoi_graph
from world.sim.truth import Truth, compute_truth

log = logging.getLogger(__name__)

ALGORITHMS = ("robust", "standard", "clairvoyant")


@dataclass
class RunOutcome:
    algorithm: str
    seed: int
    metrics: dict[str, float]
    a_hat: np.ndarray  # (m,) robot 0's final parameters
    trajectory: np.ndarray  # (ticks, n, 2)
    toured: list[int]  # basis centres in some robot's tour
    tour_counts: list[int]  # how many tours each centre is in
    variant: str = ""  # the estimator.dead_zone of an estimator comparison's run; "" for the paper's runs
    eigenvalues: np.ndarray | None = None  # (m,) of sum_i Lambda_i once every robot covers (after the tours)
    final_eigenvalues: np.ndarray | None = None  # (m,) of sum_i Lambda_i at the end
    phi_hat: np.ndarray | None = None  # (Ny, Nx) robot 0's final estimate on the integration grid
    costs: dict[str, float] = field(default_factory=dict)  # this machine's: see ``RunCosts``

    @property
    def label(self) -> str:
        return f"{self.algorithm} {self.variant}" if self.variant else self.algorithm


class RunCosts:
    """A log sink counting the bytes each robot sends (its records as they go on the wire), by kind."""

    def __init__(self) -> None:
        self.bytes: Counter = Counter()

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        if topic.startswith("/robot/"):
            self.bytes[topic.rsplit("/", 1)[1]] += len(encode(record))

    def figures(self, steps: list[float], robots: int, ticks: int) -> dict[str, float]:
        """CPU per control step (thread time, ms) and bytes per robot per tick, all and to neighbours."""
        per = max(1, robots * ticks)
        ms = np.array(steps) * 1e3
        return {
            "step_cpu_median_ms": float(np.median(ms)) if ms.size else math.nan,
            "step_cpu_p90_ms": float(np.percentile(ms, 90)) if ms.size else math.nan,
            "bytes_per_tick": sum(self.bytes.values()) / per,
            "neighbour_bytes_per_tick": (self.bytes["state"] + self.bytes["flood"]) / per,
            "bytes_per_robot": sum(self.bytes.values()) / max(1, robots),
        }


class _Spectrum:
    """on_tick: the eigenvalues of the world's sum of Lambda_i at the first tick every live robot covers;
    ``final()`` gives them at the end."""

    def __init__(self) -> None:
        self.eigenvalues: np.ndarray | None = None
        self.world = None

    def __call__(self, world, states) -> None:
        self.world = world
        if self.eigenvalues is None and all(s.phase == "cover" for s, a in zip(states, world.alive) if a):
            self.eigenvalues = np.linalg.eigvalsh(world.lambdas[world.alive].sum(axis=0))

    def final(self) -> np.ndarray | None:
        w = self.world
        return None if w is None else np.linalg.eigvalsh(w.lambdas[w.alive].sum(axis=0))


_TRUTHS: dict[str, Truth] = {}


def _worker_truth(table: dict, scenario: Scenario) -> Truth:
    """The comparison's truth, built once per worker process: its runs differ only in run.seed, run.algorithm
    and estimator.dead_zone, which the truth does not read (built again from the cache, 0.33 CPU s a run)."""
    key = dumps(table)
    if key not in _TRUTHS:
        _TRUTHS.clear()
        _TRUTHS[key] = compute_truth(scenario)
    return _TRUTHS[key]


def run_one(table: dict, algorithm: str, seed: int, variant: str = "") -> RunOutcome:
    """One lockstep run (in a worker process); ``variant``: this estimator.dead_zone instead of the table's."""
    changes: dict = {"run.seed": seed}
    if variant:
        changes["estimator.dead_zone"] = variant
    scenario = with_algorithm(replace_in(scenario_from_dict(table), **changes), algorithm)
    truth = _worker_truth(table, scenario)
    paper = "bound-17" in algorithm_of(scenario).properties  # the Lambda_i spectrum means something
    spectrum = _Spectrum() if paper else None
    costs, steps = RunCosts(), []
    result = run_lockstep(scenario, truth, on_tick=spectrum, sink=costs, step_times=steps, step_clock=time.thread_time)
    m = truth.geometry.basis.m
    counts = np.zeros(m, dtype=int)
    for ids in result.tours.values():
        for c in ids:
            counts[c] += 1
    metrics = summary(result, truth)
    inside = truth.geometry.region.contains(truth.geometry.basis.centres, tol=1e-9)
    metrics["centres_toured"] = float(np.count_nonzero(counts[inside] > 0)) if algorithm == "robust" else math.nan
    metrics["centres_total"] = float(np.count_nonzero(inside))
    metrics["centres_toured_twice"] = float(np.count_nonzero(counts[inside] > 1)) if algorithm == "robust" else math.nan
    if algorithm == "clairvoyant":  # it knows phi and learns nothing: its estimate's figures mean nothing
        for key in ("l2", "linf", "l2_over_optimal", "max_param_error", "consensus", "bound"):
            metrics[key] = math.nan
    return RunOutcome(
        algorithm=algorithm,
        seed=seed,
        metrics=metrics,
        a_hat=getattr(result.final_states[0], "a_hat", None),
        trajectory=result.trajectory,
        toured=[int(i) for i in np.flatnonzero(counts)],
        tour_counts=counts.tolist(),
        variant=variant,
        eigenvalues=None if spectrum is None else spectrum.eigenvalues,
        final_eigenvalues=None if spectrum is None else spectrum.final(),
        phi_hat=_final_estimate(scenario, truth, result),
        costs=costs.figures(steps, scenario.robots.count, len(result.trajectory)),
    )


def _final_estimate(scenario: Scenario, truth: Truth, result) -> np.ndarray | None:
    """Robot 0's (or the first live robot's) last estimate of phi on the integration grid."""
    from world.sim.model import algorithm_reader

    if not result.final_records:
        return None
    algorithm = algorithm_of(scenario)
    record = result.final_records.get(0, next(iter(result.final_records.values())))
    g = truth.geometry.grid
    return algorithm.estimate(algorithm_reader(scenario, truth, algorithm), record, g.xs, g.ys)


def run_comparison(
    scenario: Scenario,
    seeds: list[int],
    *,
    workers: int = 2,
    algorithms: tuple[str, ...] = ALGORITHMS,
    estimators: tuple[str, ...] = (),
    truth: Truth | None = None,
) -> tuple[Truth, list[RunOutcome]]:
    """The paper's runs (algorithms x seeds) and, for each of ``estimators`` (estimator.dead_zone values), the
    robust algorithm with that dead zone (``RunOutcome.variant`` set). The scenario's own dead zone reuses
    the robust runs: the same scenario gives the same run."""
    truth = truth or compute_truth(scenario)  # fills the cache before the workers start
    table = scenario_to_dict(scenario)
    own = scenario.estimator.dead_zone if "robust" in algorithms else None
    jobs = [(a, s, "") for a in algorithms for s in seeds]
    jobs += [("robust", s, v) for v in estimators if v != own for s in seeds]
    if workers <= 1:
        done = [run_one(table, a, s, v) for a, s, v in jobs]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            # the longest first, so that no worker starts one as the others finish; results in job order
            order = sorted(range(len(jobs)), key=lambda i: _expected_cost(jobs[i]))
            futures = {i: pool.submit(run_one, table, *jobs[i]) for i in order}
            done = [futures[i].result() for i in range(len(jobs))]
    if own in estimators:
        done += [replace(o, variant=own) for o in done if o.algorithm == "robust" and not o.variant]
    return truth, done


def _expected_cost(job: tuple[str, int, str]) -> int:
    """Longest first: the standard algorithm (seed 0 of the default: 60 simulated s and 17.8 CPU s, against
    32.6 s and 9.1 CPU s robust), then the robust runs, then the clairvoyant (a few simulated seconds)."""
    return {"standard": 0, "robust": 1}.get(job[0], 2)


def paper_runs(outcomes: list[RunOutcome]) -> list[RunOutcome]:
    """The runs of the paper's comparison (not an estimator comparison's)."""
    return [o for o in outcomes if not o.variant]


def algorithms_present(outcomes: list[RunOutcome]) -> list[str]:
    """The algorithms of the runs, the paper's first, then the others in the order they ran."""
    seen = list(dict.fromkeys(o.algorithm for o in outcomes))
    return [a for a in ALGORITHMS if a in seen] + [a for a in seen if a not in ALGORITHMS]


def parse_algorithms(text: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``robust,l2,gp``: (the algorithms, the robust dead-zone variants). An entry is an algorithm's name
    (built in or a plugin), ``robust:<dead zone>``, or a dead zone alone (``l2``: robust with it)."""
    from agents.estimator import DEAD_ZONES
    from agents.plugins import find
    from protocol.errors import ConfigError

    algorithms: list[str] = []
    variants: list[str] = []
    for entry in dict.fromkeys(part.strip() for part in text.split(",") if part.strip()):
        name, _, variant = entry.partition(":")
        if not variant and name in DEAD_ZONES:
            name, variant = "robust", name
        if variant:
            if name != "robust" or variant not in DEAD_ZONES:
                raise ConfigError("--algorithms", "robust:<dead zone> with one of " + ", ".join(DEAD_ZONES), entry)
            variants.append(variant)
        else:
            find(name, key="--algorithms")
            algorithms.append(name)
    if not algorithms and not variants:
        raise ConfigError("--algorithms", "a comma-separated list of algorithms, e.g. robust,l2,gp", text)
    return tuple(algorithms), tuple(variants)


def costs_table(outcomes: list[RunOutcome]) -> str:
    """Markdown: what each algorithm's runs cost on this machine (median over seeds)."""
    rows = (
        ("CPU per control step, median (ms)", "step_cpu_median_ms", 3),
        ("CPU per control step, p90 (ms)", "step_cpu_p90_ms", 3),
        ("bytes sent per robot per tick", "bytes_per_tick", 0),
        ("... of them to neighbours", "neighbour_bytes_per_tick", 0),
        ("bytes sent per robot in the run", "bytes_per_robot", 0),
    )
    labels = list(dict.fromkeys(o.label for o in outcomes))
    lines = ["| | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for text, key, digits in rows:
        cells = []
        for label in labels:
            vals = [o.costs[key] for o in outcomes if o.label == label and math.isfinite(o.costs.get(key, math.nan))]
            cells.append(f"{statistics.median(vals):,.{digits}f}" if vals else "-")
        lines.append(f"| {text} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the claims


@dataclass
class Claim:
    text: str
    value: str
    holds: bool


def _mean(values: list[float]) -> float:
    return statistics.fmean(values) if values else math.nan


def _sd(values: list[float]) -> float:
    return statistics.stdev(values) if len(values) > 1 else 0.0


def claims(truth: Truth, outcomes: list[RunOutcome]) -> list[Claim]:
    """The paper's claims as figures, on the runs given (issue 2's thresholds)."""
    outcomes = paper_runs(outcomes)
    by = {a: [o for o in outcomes if o.algorithm == a] for a in ALGORITHMS}
    robust, standard = by["robust"], by["standard"]
    out: list[Claim] = []
    if robust:
        toured = [o.metrics["centres_toured"] / o.metrics["centres_total"] for o in robust]
        twice = max(o.metrics["centres_toured_twice"] for o in robust)
        out.append(
            Claim(
                "every basis centre lies in some robust robot's tour",
                f"{min(toured):.0%} of centres toured in the worst seed, "
                f"{'each exactly once' if twice == 0 else f'up to {twice:.0f} in two tours'}",
                min(toured) == 1.0,
            )
        )
        ratio = [o.metrics["l2"] / truth.optimal.l2 for o in robust]
        out.append(
            Claim(
                "robust L2(phi_hat - phi) <= 2x the optimal reconstruction's",
                f"{_mean(ratio):.2f}x on average, {max(ratio):.2f}x worst (goal 1.5x)",
                max(ratio) <= 2.0,
            )
        )
        pe = max(o.metrics["max_centroid_error"] for o in robust)
        cs = max(o.metrics["consensus"] for o in robust)
        out.append(
            Claim(
                "final robust max |p_i - C_hat_i| <= 0.01 and consensus spread <= 0.01",
                f"{pe:.4f} and {cs:.4f} worst",
                pe <= 0.01 and cs <= 0.01,
            )
        )
        cost = [o.metrics["cost_ratio"] for o in robust]
        clair = [o.metrics["cost_ratio"] for o in by["clairvoyant"]]
        out.append(
            Claim(
                "robust final true cost / k-means optimum <= 1.06 on average",
                f"{_mean(cost):.3f} +- {_sd(cost):.3f} (clairvoyant {_mean(clair):.3f})",
                _mean(cost) <= 1.06,
            )
        )
    if robust and standard:
        ratio = _mean([o.metrics["l2"] for o in standard]) / _mean([o.metrics["l2"] for o in robust])
        out.append(
            Claim("the standard algorithm stays local: its L2 >= 4x the robust one's", f"{ratio:.1f}x", ratio >= 4.0)
        )
    return out


def metrics_table(truth: Truth, outcomes: list[RunOutcome], scenario: Scenario | None = None) -> str:
    """Markdown: mean +- sd over seeds per algorithm, and bound (17) beside the true error."""
    outcomes = paper_runs(outcomes)
    rows = [
        ("cost / k-means optimum", "cost_ratio", 3),
        ("L2(phi_hat - phi)", "l2", 4),
        ("L2 / optimal reconstruction's", "l2_over_optimal", 2),
        ("Linf(phi_hat - phi)", "linf", 3),
        ("max abs(p_i - C_hat_i)", "max_centroid_error", 4),
        ("consensus spread", "consensus", 4),
        ("max abs(a_hat_i - a)", "max_param_error", 3),
        ("bound (17)", "bound", 2),
        ("converged at (s)", "end_time", 1),
        ("centres toured", "centres_toured", 0),
    ]
    present = algorithms_present(outcomes)
    seeds = sorted({o.seed for o in outcomes})
    lines = [f"| seeds {seeds[0]}-{seeds[-1]} | " + " | ".join(present) + " |", "|---|" + "---|" * len(present)]
    for label, key, digits in rows:
        cells = []
        for a in present:
            vals = [o.metrics[key] for o in outcomes if o.algorithm == a and math.isfinite(o.metrics[key])]
            cells.append("-" if not vals else f"{_mean(vals):.{digits}f} +- {_sd(vals):.{digits}f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Optimal reconstruction (LP, eq 5): phi_eps_max = {truth.optimal.phi_eps_max:.4f}, "
        f"L2 = {truth.optimal.l2:.4f}. Weighted k-means optimum (50 restarts): H = {truth.kmeans_cost:.6f}."
    )
    lines += bound_lines(truth, outcomes, scenario)
    return "\n".join(lines)


def bound_lines(truth: Truth, outcomes: list[RunOutcome], scenario: Scenario | None = None) -> list[str]:
    """Bound (17) next to the true error, said plainly when it is not small, with what makes it large."""
    robust = [o for o in outcomes if o.algorithm == "robust" and math.isfinite(o.metrics["bound"])]
    if not robust:
        return []
    bound = _mean([o.metrics["bound"] for o in robust])
    error = _mean([o.metrics["max_param_error"] for o in robust])
    out = [
        "",
        f"Bound (17), robust runs: {bound:.3g} against a true max |a_hat_i - a| of {error:.3g} "
        f"({bound / error:.0f}x the true error).",
    ]
    if scenario is not None:
        e = scenario.estimator
        verdict = bound_verdict(bound, largest_param_error(truth.optimal.a, a_min=e.a_min, a_max=e.a_max))
        out[-1] += f" It is {verdict}."
    eig = [o.final_eigenvalues for o in robust if o.final_eigenvalues is not None]
    if eig:
        low, high = _mean([float(v[0]) for v in eig]), _mean([float(v[-1]) for v in eig])
        numerator = _mean(
            [o.metrics["bound"] * float(o.final_eigenvalues[0]) for o in robust if o.final_eigenvalues is not None]
        )
        out[-1] += (
            f" At the end the eigenvalues of sum_i Lambda_i run from {low:.3g} to {high:.3g} "
            f"(fig_bound_eigenvalues.png): the bound divides by the smallest, and its numerator, "
            f"sum_j 2 |Lambda_j^1/2| (|Lambda_j^-1/2 beta_j| phi_eps_max + |Lambda_j^-1/2 Lambda_0| a_max) = "
            f"{numerator:.3g}, adds up every robot's worst case along its whole path."
        )
    return out


def comparison_document(scenario: Scenario, truth: Truth, outcomes: list[RunOutcome]) -> dict:
    """The comparison as plain data (``metrics.json``, ``rac compare --json``): the scenario, the optimal
    reconstruction, every run's metrics (the estimator variants' with their ``variant``) and the claims."""
    return {
        "scenario": scenario_to_dict(scenario),
        "optimal": {
            "phi_eps_max": truth.optimal.phi_eps_max,
            "eps_lp": truth.optimal.eps_lp,
            "l2": truth.optimal.l2,
            "kmeans_cost": truth.kmeans_cost,
        },
        "runs": [
            {
                "algorithm": o.algorithm,
                "seed": o.seed,
                "metrics": o.metrics,
                **({"variant": o.variant} if o.variant else {}),
            }
            for o in outcomes
        ],
        "claims": [c.__dict__ for c in claims(truth, outcomes)],
    }


def write_outputs(out_dir: Path, scenario: Scenario, truth: Truth, outcomes: list[RunOutcome]) -> dict[str, Path]:
    """Figures 3 and 4, the spectrum behind bound (17), and metrics.md/.csv/.json, of the paper's runs."""
    from world.analysis import figures  # matplotlib: not for the pool's workers, which only run

    outcomes = paper_runs(outcomes)
    out_dir.mkdir(parents=True, exist_ok=True)
    g = truth.geometry
    first = {a: next((o for o in outcomes if o.algorithm == a), None) for a in algorithms_present(outcomes)}
    first.update({a: None for a in ALGORITHMS if a not in first})
    others = [a for a in first if a not in ALGORITHMS]  # plugins: their own panels after the paper's
    panels = [("(a) true phi", truth.phi_grid), ("(b) optimal reconstruction", truth.model_grid)]
    for label, a in (("(c) robust", "robust"), ("(d) standard", "standard")):
        o = first[a]
        if o is not None:
            panels.append((f"{label}, seed {o.seed}", g.basis.on_grid(o.a_hat, g.grid.gx, g.grid.gy)))
    for a in others:
        o = first[a]
        if o is not None and o.phi_hat is not None:
            panels.append((f"{a}, seed {o.seed}", o.phi_hat))
    paths = {"fig3": figures.field_panels(out_dir / "fig3_weighting_functions.png", panels, g.region)}
    traj_panels = []
    for label, a in (("(a) robust", "robust"), ("(b) standard", "standard"), *((a, a) for a in others)):
        o = first[a]
        if o is not None:
            _, cells = voronoi_graph(g.region, o.trajectory[-1])
            traj_panels.append((f"{label}, seed {o.seed}", o.trajectory, cells))
    if traj_panels:
        paths["fig4"] = figures.trajectory_panels(
            out_dir / "fig4_trajectories.png", traj_panels, g.region, centres=g.basis.centres
        )
    spectra = []
    for o in (first["robust"], first["standard"]):
        if o is not None and o.algorithm == "robust" and o.eigenvalues is not None:
            spectra.append((f"robust, seed {o.seed}, every robot covering", o.eigenvalues))
        if o is not None and o.final_eigenvalues is not None:
            spectra.append((f"{o.algorithm}, seed {o.seed}, at the end", o.final_eigenvalues))
    if spectra:
        paths["bound"] = figures.spectrum_plot(out_dir / "fig_bound_eigenvalues.png", spectra)
    table = metrics_table(truth, outcomes, scenario)
    found = claims(truth, outcomes)
    md = [f"# Paper comparison: {scenario.run.name}", "", table, "", "## Claims", ""]
    md += [f"- [{'x' if c.holds else ' '}] {c.text}: {c.value}" for c in found]
    (out_dir / "metrics.md").write_text("\n".join(md) + "\n")
    keys = sorted({k for o in outcomes for k in o.metrics})
    with (out_dir / "metrics.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["algorithm", "seed", *keys])
        for o in outcomes:
            writer.writerow([o.algorithm, o.seed, *(o.metrics[k] for k in keys)])
    (out_dir / "metrics.json").write_text(dumps(comparison_document(scenario, truth, outcomes), indent=1))
    paths.update(table=out_dir / "metrics.md", csv=out_dir / "metrics.csv", json=out_dir / "metrics.json")
    return paths


def write_costs(out_dir: Path, outcomes: list[RunOutcome]) -> dict[str, Path]:
    """costs.md and costs.json: what the runs cost on this machine (apart from metrics.*, which do not vary)."""
    (out_dir / "costs.md").write_text("# What each algorithm costs here\n\n" + costs_table(outcomes) + "\n")
    rows = [{"algorithm": o.label, "seed": o.seed, **o.costs} for o in outcomes]
    (out_dir / "costs.json").write_text(dumps({"runs": rows}, indent=1))
    return {"costs": out_dir / "costs.md", "costs_json": out_dir / "costs.json"}
