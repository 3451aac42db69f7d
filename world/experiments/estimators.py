"""``rac compare --estimators verbatim,safe,...``: the robust algorithm with each estimator.dead_zone variant
(docs/dead-zone.md), beside the paper's standard and clairvoyant runs, on one scenario over the same seeds.

The rows and figures are extra outputs (estimators.md, estimators.json, fig_estimators*.png): the paper's
comparison (metrics.*) is written exactly as without them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from agents.estimator import DEAD_ZONES
from protocol.errors import ConfigError
from protocol.scenario import Scenario
from protocol.wire import dumps
from world.analysis import figures
from world.experiments.compare import RunOutcome, _mean, _sd, paper_runs
from world.sim.truth import Truth

ROWS = (
    ("cost / k-means", "cost_ratio", 3),
    ("L2(phi_hat - phi)", "l2", 4),
    ("L2 / optimal", "l2_over_optimal", 2),
    ("Linf", "linf", 3),
    ("consensus spread", "consensus", 4),
    ("max abs(p - C_hat)", "max_centroid_error", 4),
    ("converged", "converged", 0),
    ("end (s)", "end_time", 1),
)


def parse_estimators(text: str) -> tuple[str, ...]:
    """``verbatim,safe,l2``: known estimator.dead_zone values, in order, without repeats."""
    names = tuple(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    unknown = [n for n in names if n not in DEAD_ZONES]
    if not names or unknown:
        raise ConfigError(
            "--estimators",
            "a comma-separated list of " + ", ".join(DEAD_ZONES),
            text if not names else ", ".join(unknown),
        )
    return names


def groups(outcomes: list[RunOutcome], estimators: tuple[str, ...]) -> list[tuple[str, list[RunOutcome]]]:
    """(label, runs) per variant in the order asked, then the standard and clairvoyant baselines if run."""
    out = [(v, [o for o in outcomes if o.variant == v]) for v in estimators]
    for a in ("standard", "clairvoyant"):
        runs = [o for o in paper_runs(outcomes) if o.algorithm == a]
        if runs:
            out.append((a, runs))
    return [(label, runs) for label, runs in out if runs]


def estimator_table(truth: Truth, outcomes: list[RunOutcome], estimators: tuple[str, ...], *, title: str = "") -> str:
    """Markdown: one row per variant (mean +- sd over seeds), then the baselines."""
    seeds = sorted({o.seed for o in outcomes})
    head = f"| {title or 'estimator'} (seeds {seeds[0]}-{seeds[-1]}) | " + " | ".join(r[0] for r in ROWS) + " |"
    lines = [head, "|---|" + "---|" * len(ROWS)]
    for label, runs in groups(outcomes, estimators):
        cells = []
        for _, key, digits in ROWS:
            vals = [o.metrics[key] for o in runs if math.isfinite(o.metrics[key])]
            if key == "converged":
                cells.append(f"{sum(v > 0 for v in vals)}/{len(runs)}")
                continue
            cells.append(
                "-"
                if not vals
                else f"{_mean(vals):.{digits}f}" + (f" +- {_sd(vals):.{digits}f}" if len(vals) > 1 else "")
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"phi_eps_max = {truth.optimal.phi_eps_max:.4f}, optimal reconstruction's L2 = "
        f"{truth.optimal.l2:.4f}, k-means H = {truth.kmeans_cost:.6f}; converged: the runs that met the "
        "stopping rule (max |p_i - C_hat_i| and spread below 0.005 for 1 s) before the time limit."
    )
    return "\n".join(lines)


def bar_figure(path: Path, outcomes: list[RunOutcome], estimators: tuple[str, ...], *, title: str = "") -> Path:
    """Cost / k-means and L2 / optimal per variant: bars at the mean, a dot per seed."""
    rows = groups(outcomes, estimators)
    fig = Figure(figsize=(3.2 + 0.9 * len(rows), 3.8), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, (label, key, line) in zip(
        axes,
        (("cost / k-means optimum", "cost_ratio", 1.05), ("L2 / optimal reconstruction's", "l2_over_optimal", 1.0)),
    ):
        for k, (_, runs) in enumerate(rows):
            vals = np.array([o.metrics[key] for o in runs if math.isfinite(o.metrics[key])])
            if vals.size:
                ax.bar(k, vals.mean(), color="tab:blue" if k < len(estimators) else "0.7", width=0.7)
                ax.plot(np.full(vals.size, k), vals, "k.", ms=4)
        ax.axhline(line, color="tab:red", ls=":", lw=1)
        if key == "cost_ratio":
            ax.set_ylim(bottom=0.9)
        ax.set_xticks(range(len(rows)), [name for name, _ in rows], rotation=30, fontsize=8)
        ax.set_title(label, fontsize=9)
        if key == "l2_over_optimal":
            ax.set_yscale("log")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    return path


def write_estimators(
    out_dir: Path, scenario: Scenario, truth: Truth, outcomes: list[RunOutcome], estimators: tuple[str, ...]
) -> dict[str, Path]:
    """estimators.md, estimators.json, the bar figure and each variant's phi_hat (first seed)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    name = f"{scenario.run.name}, {scenario.field.kind} field"
    table = estimator_table(truth, outcomes, estimators, title=name)
    (out_dir / "estimators.md").write_text(f"# Estimators: {name}\n\n{table}\n")
    runs = [
        {"estimator": o.variant or o.algorithm, "seed": o.seed, "metrics": o.metrics}
        for label, group in groups(outcomes, estimators)
        for o in group
    ]
    (out_dir / "estimators.json").write_text(
        dumps(
            {
                "estimators": list(estimators),
                "field": scenario.field.kind,
                "optimal": {
                    "phi_eps_max": truth.optimal.phi_eps_max,
                    "l2": truth.optimal.l2,
                    "kmeans_cost": truth.kmeans_cost,
                },
                "runs": runs,
            },
            indent=1,
        )
    )
    g = truth.geometry
    panels = [("true phi", truth.phi_grid), ("optimal reconstruction", truth.model_grid)]
    for label, group in groups(outcomes, estimators):
        if label in estimators:
            panels.append((f"{label}, seed {group[0].seed}", g.basis.on_grid(group[0].a_hat, g.grid.gx, g.grid.gy)))
    return {
        "estimators_table": out_dir / "estimators.md",
        "estimators_json": out_dir / "estimators.json",
        "estimators_bars": bar_figure(out_dir / "fig_estimators.png", outcomes, estimators, title=name),
        "estimators_fields": figures.field_panels(out_dir / "fig_estimators_fields.png", panels, g.region),
    }
