"""``rac study algorithms``: the robust law (and its l2 dead zone), the standard and clairvoyant baselines and
the Gaussian-process plugin on four fields, without faults, at 20% and 40% packet loss and with clock skew,
written as a results page (docs/results/algorithms.md) with its figures, stamped with what produced it.

Each cell of the table is ``rac compare --algorithms ...`` on one field and one condition (lockstep, the
default team and gains, the same seeds for every algorithm). Loss acts on every message between robots
(``faults.scope = robots``: states and floods, the GP's relayed samples among them) for the whole run.
"""

from __future__ import annotations

import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from protocol.config import load_scenario
from protocol.wire import dumps
from world.experiments.compare import RunOutcome, run_comparison
from world.sim.truth import compute_truth

ALGORITHMS = ("robust", "standard", "clairvoyant", "gp")
VARIANTS = ("l2",)  # robust with this dead zone: the README's recommendation for measured fields
LABELS = ("robust", "robust l2", "standard", "gp", "clairvoyant")
CHAMBER = ["field.columns=['x_cm','y_cm','par_umol_m2_s']", "field.select=['condition=noFelt','dist_from_lamp_cm=21']"]
CONDITIONS = {
    "no loss": [],
    "20% loss": ["faults.loss=bernoulli", "faults.loss_rate=0.2", "faults.scope=robots"],
    "40% loss": ["faults.loss=bernoulli", "faults.loss_rate=0.4", "faults.scope=robots"],
    "clock skew": ["clocks.offset_max=0.05", "clocks.drift_ppm_max=100", "faults.airtime=0.005"],
}
SKEW_NOTE = "offsets up to 50 ms (a slot is T/n = 50 ms), drifts up to 100 ppm, 5 ms of airtime per broadcast"


@dataclass(frozen=True)
class Field:
    name: str
    title: str
    overrides: tuple[str, ...]


def fields(chamber: Path | None) -> list[Field]:
    """The four fields; the chamber's measured map only when its CSV is given."""
    out = [
        Field("lamps", "default lamps (modelled)", ()),
        Field("mixture", "Gaussian mixture", ("field.kind=mixture",)),
        Field("rough", "rough fractal (generated)", ("field.kind=rough",)),
    ]
    if chamber is not None:
        measured = ("field.kind=samples", f"field.path='{chamber}'", *CHAMBER)
        out.insert(2, Field("chamber", "chamber PAR map (measured)", measured))
    return out


def study_cells(seeds: list[int], chamber: Path | None) -> int:
    """How many lockstep runs the study makes."""
    return len(fields(chamber)) * len(CONDITIONS) * len(seeds) * (len(ALGORITHMS) + len(VARIANTS))


@dataclass
class Cell:
    field: str
    condition: str
    outcomes: list[RunOutcome]
    optimal_l2: float


def run_study(
    *, seeds: list[int], workers: int, chamber: Path | None, overrides: list[str], progress=print
) -> tuple[list[Cell], dict[str, float]]:
    """Every field x condition; (the cells, wall seconds per field)."""
    cells, seconds = [], {}
    for f in fields(chamber):
        started = time.perf_counter()
        base = [*f.overrides, *overrides]
        truth = compute_truth(load_scenario(None, base))
        for condition, extra in CONDITIONS.items():
            progress(f"study algorithms: {f.name}, {condition} ({len(seeds)} seeds)")
            scenario = load_scenario(None, [*base, *extra])
            _, outcomes = run_comparison(
                scenario, seeds, workers=workers, algorithms=ALGORITHMS, estimators=VARIANTS, truth=truth
            )
            cells.append(Cell(f.name, condition, outcomes, truth.optimal.l2))
        seconds[f.name] = time.perf_counter() - started
    return cells, seconds


# ----------------------------------------------------------------------------- figures of a cell


def _of(cell: Cell, label: str) -> list[RunOutcome]:
    return [o for o in cell.outcomes if o.label == label]


def _finite(values: list[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def figures_of(cell: Cell, label: str) -> dict[str, float]:
    """Mean cost / k-means and L2 / optimal, runs converged, mean time to converge (of those), median CPU per
    step and bytes per robot per tick, of one algorithm's runs in a cell (NaN where it has none)."""
    runs = _of(cell, label)
    mean = lambda vs: statistics.fmean(vs) if vs else math.nan  # noqa: E731
    median = lambda vs: statistics.median(vs) if vs else math.nan  # noqa: E731
    converged = [o for o in runs if o.metrics["converged"] > 0]
    return {
        "runs": len(runs),
        "cost_ratio": mean(_finite([o.metrics["cost_ratio"] for o in runs])),
        "cost_ratio_sd": statistics.stdev(_finite([o.metrics["cost_ratio"] for o in runs])) if len(runs) > 1 else 0.0,
        "l2_over_optimal": mean(_finite([o.metrics["l2_over_optimal"] for o in runs])),
        "converged": len(converged),
        "converge_s": mean([o.metrics["end_time"] for o in converged]),
        "step_cpu_ms": median(_finite([o.costs["step_cpu_median_ms"] for o in runs])),
        "bytes_per_tick": median([o.costs["bytes_per_tick"] for o in runs]),
        "bytes_per_robot": median([o.costs["bytes_per_robot"] for o in runs]),
    }


def _cell_text(f: dict[str, float], key: str, digits: int) -> str:
    v = f[key]
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def table(cells: list[Cell]) -> list[str]:
    """One row per field, condition and algorithm."""
    head = (
        "| field | condition | algorithm | cost / k-means | L2 / optimal | converged | time to converge (s) "
        "| CPU per step (ms) | bytes per robot per tick | bytes per robot |"
    )
    lines = [head, "|" + "---|" * 10]
    for cell in cells:
        for k, label in enumerate(LABELS):
            f = figures_of(cell, label)
            if not f["runs"]:
                continue
            cost = "-" if not math.isfinite(f["cost_ratio"]) else f"{f['cost_ratio']:.3f} +- {f['cost_ratio_sd']:.3f}"
            l2 = "-" if label == "clairvoyant" else _cell_text(f, "l2_over_optimal", 2)
            lines.append(
                f"| {cell.field if k == 0 else ''} | {cell.condition if k == 0 else ''} | {label} | {cost} | {l2} | "
                f"{f['converged']}/{f['runs']} | {_cell_text(f, 'converge_s', 1)} | "
                f"{_cell_text(f, 'step_cpu_ms', 2)} | "
                f"{f['bytes_per_tick']:,.0f} | {f['bytes_per_robot']:,.0f} |"
            )
    return lines


def winners(cells: list[Cell]) -> list[str]:
    """Per field and condition, which learner (clairvoyant aside: it is told phi) is best by each measure."""
    learners = [label for label in LABELS if label != "clairvoyant"]
    measures = (
        ("lowest cost", "cost_ratio"),
        ("lowest L2", "l2_over_optimal"),
        (f"fastest to converge within {GOOD_COST:g} of k-means", "converge_s"),
        ("least CPU per step", "step_cpu_ms"),
        ("fewest bytes per tick", "bytes_per_tick"),
    )
    lines = ["| field | condition | " + " | ".join(m[0] for m in measures) + " |", "|" + "---|" * (2 + len(measures))]
    tally: dict[tuple[str, str], int] = {}
    for cell in cells:
        figs = {label: figures_of(cell, label) for label in learners}
        row = []
        for text, key in measures:
            have = {label: f[key] for label, f in figs.items() if f["runs"] and math.isfinite(f[key])}
            if key == "converge_s":  # only where every run converged, and to a good configuration
                have = {k: v for k, v in have.items() if _converged_well(figs[k])}
            best = min(have, key=have.get) if have else None
            row.append("-" if best is None else best)
            if best is not None:
                tally[(text, best)] = tally.get((text, best), 0) + 1
        lines.append(f"| {cell.field} | {cell.condition} | " + " | ".join(row) + " |")
    lines.append("")
    for text, _ in measures:
        counts = sorted(((n, label) for (t, label), n in tally.items() if t == text), reverse=True)
        lines.append(f"- {text}: " + ", ".join(f"{label} in {n} of {len(cells)}" for n, label in counts) + ".")
    return lines


GOOD_COST = 1.05  # a configuration within 5% of the weighted k-means optimum


def _converged_well(f: dict[str, float]) -> bool:
    return f["converged"] == f["runs"] > 0 and f["cost_ratio"] <= GOOD_COST


def bar_figure(path: Path, cells: list[Cell], key: str, ylabel: str, *, log: bool = False) -> Path:
    """One panel per field: the measure per condition, a bar per algorithm (mean over seeds)."""
    names = list(dict.fromkeys(c.field for c in cells))
    labels = [label for label in LABELS if not (key == "l2_over_optimal" and label == "clairvoyant")]
    fig = Figure(figsize=(3.6 * len(names), 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    width = 0.8 / len(labels)
    top = 1.3 if key == "cost_ratio" else None  # the standard baseline's 1.6 would flatten the others
    for ax, name in zip(axes, names):
        row = [c for c in cells if c.field == name]
        for k, label in enumerate(labels):
            values = np.array([figures_of(c, label)[key] for c in row])
            x = np.arange(len(row)) + (k - (len(labels) - 1) / 2) * width
            ax.bar(x, values if top is None else np.minimum(values, top), width, label=label, color=f"C{k}")
            for xi, v in zip(x, values):
                if top is not None and v > top:  # a clipped bar says its value
                    ax.text(xi, top * 0.995, f"{v:.2f}", rotation=90, ha="center", va="top", fontsize=6, color="white")
        ax.set_xticks(range(len(row)), [c.condition for c in row], fontsize=8)
        ax.set_title(name, fontsize=10)
        if log:
            ax.set_yscale("log")
        else:
            ax.set_ylim(0.95, top)
        ax.axhline(1.0, color="black", lw=0.6, ls=":")
    axes[0].set_ylabel(ylabel)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=len(labels), fontsize=8)
    fig.savefig(path, dpi=110)
    return path


def estimates_figure(path: Path, cells: list[Cell], chamber: Path | None, overrides: list[str]) -> Path:
    """Each field without loss: the true phi, then each learner's final phi_hat (first seed)."""
    from world.analysis.figures import field_panels

    learners = ("robust", "robust l2", "gp")
    rows = []
    for f in fields(chamber):
        cell = next(c for c in cells if c.field == f.name and c.condition == "no loss")
        truth = compute_truth(load_scenario(None, [*f.overrides, *overrides]))
        panels = [(f"{f.name}: true phi", truth.phi_grid)]
        g = truth.geometry
        for label in learners:
            o = _of(cell, label)[0]
            grid = o.phi_hat if o.phi_hat is not None else g.basis.on_grid(o.a_hat, g.grid.gx, g.grid.gy)
            panels.append((f"{label}, seed {o.seed}", grid))
        rows.append(field_panels(path.with_name(f"{path.stem}_{f.name}.png"), panels, g.region))
    return rows[0].parent


# ----------------------------------------------------------------------------- the page


def stamp(argv: list[str]) -> dict[str, str]:
    """What produced the page: commit, date, CPU model, cores, the command line."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "unknown", ""
    model = next(
        (line.split(":", 1)[1].strip() for line in _cpuinfo() if line.startswith("model name")), platform.processor()
    )
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "commit": (commit or "unknown") + (" (with uncommitted changes)" if dirty else ""),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpu": model or "unknown",
        "cores": str(cores),
        "command": shlex.join(["rac", *argv]),
        "python": sys.version.split()[0],
    }


def _cpuinfo() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return []


def write_page(
    out: Path, cells: list[Cell], info: dict[str, str], *, seeds: list[int], chamber: Path | None, overrides: list[str]
) -> Path:
    """algorithms.md, algorithms.json and the figures, in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    bar_figure(out / "algorithms_cost.png", cells, "cost_ratio", "cost / k-means optimum")
    bar_figure(out / "algorithms_l2.png", cells, "l2_over_optimal", "L2 / optimal reconstruction's", log=True)
    estimates_figure(out / "algorithms_estimates.png", cells, chamber, overrides)
    names = [f.name for f in fields(chamber)]
    s = load_scenario(None, overrides)
    team = f"{s.robots.count} robots, a {s.basis.per_side} x {s.basis.per_side} basis, a {s.run.duration:g} s limit"
    md = [
        "# Results: the robust law against a Gaussian-process baseline",
        "",
        f"Written by `{info['command']}` at commit {info['commit']} on {info['date']}, on {info['cores']} cores of "
        f"{info['cpu']} (Python {info['python']}). Nothing on this page is typed by hand: run the command again to "
        "redo it.",
        "",
        f"Lockstep runs of {team} and the default gains, seeds {seeds[0]}-{seeds[-1]} "
        f"on each of {', '.join(names)}"
        + ("" if chamber else " (the chamber's measured map was not given: `--chamber CSV`)")
        + ". Loss is Bernoulli at every receiver, on states and floods alike (`faults.scope = robots`), all run "
        f"long; skew is {SKEW_NOTE}. cost / k-means is the final true cost over the weighted k-means optimum; L2 / "
        "optimal is the mean L2(phi_hat - phi) over the robots against the L-infinity-optimal reconstruction's in "
        "the paper's basis; time to converge is the mean over the runs that met the stopping rule; CPU per step is "
        "one robot's control step (thread time, median); bytes are what a robot sends (every key: state, flood, "
        "command, events).",
        "",
        *table(cells),
        "",
        "![cost / k-means](algorithms_cost.png)",
        "",
        "![L2 / optimal reconstruction's](algorithms_l2.png)",
        "",
        *(f"![{n}: true phi and each learner's estimate](algorithms_estimates_{n}.png)" for n in names),
        "",
        "## Where each method wins",
        "",
        "Among the learners (the clairvoyant baseline is told phi: it is the reference, not a contender):",
        "",
        *winners(cells),
        "",
    ]
    page = out / "algorithms.md"
    page.write_text("\n".join(md))
    rows = [
        {"field": c.field, "condition": c.condition, "algorithm": label, **figures_of(c, label)}
        for c in cells
        for label in LABELS
    ]
    (out / "algorithms.json").write_text(dumps({"stamp": info, "seeds": seeds, "rows": rows}, indent=1))
    return page
