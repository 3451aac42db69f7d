"""``rac basis``: how well each basis size fits the scenario's field, and what ``basis.per_side = "auto"`` picks.

Per centres per side: phi_eps_max (the robots' bound, as a fraction of phi's range too), the LP's own
objective, the L2 error of the LP reconstruction, and the median control-step time of one robot. The
LPs are cached on disk (``world.sim.truth``); a first run over 5 to 40 per side takes a few minutes.
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure

from agents.geometry import make_region
from protocol.scenario import Scenario
from world.sim.basis_fit import WARN_FRACTION, SizeFit, choose_per_side, field_range, fit_size
from world.sim.fields import Field, build_field

DEFAULT_SIZES = tuple(range(5, 41, 5))


def basis_table(
    scenario: Scenario, sizes: list[int], *, base_dir: Path | None = None
) -> tuple[Field, float, list[SizeFit]]:
    """(the field, phi's range over Q, one fit per size)."""
    field = build_field(scenario.field, make_region(scenario.region.vertices), base_dir=base_dir)
    spread = field_range(field, make_region(scenario.region.vertices))
    return field, spread, [fit_size(scenario, field, size) for size in sizes]


def render_table(fits: list[SizeFit], spread: float, scenario: Scenario) -> str:
    """Markdown: one row per size."""
    target = scenario.basis.auto_target
    lines = [
        "| per side | m | phi_eps_max | / phi's range | LP objective | L2 of the LP reconstruction | "
        "control step (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in fits:
        flag = "" if f.phi_eps_max <= target * spread else " (over target)"
        lines.append(
            f"| {f.per_side} | {f.m} | {f.phi_eps_max:.4f} | {f.phi_eps_max / spread:.1%}{flag} | "
            f"{f.eps_lp:.4f} | {f.l2:.4f} | {1e3 * f.step_s:.2f} |"
        )
    lines.append("")
    lines.append(
        f"phi's range over Q: {spread:.4f}. Target for basis.per_side = auto: phi_eps_max at most "
        f"{target:.0%} of it ({target * spread:.4f}), control step at most "
        f"{1e3 * scenario.basis.auto_step_budget:.2f} ms. Runs warn above {WARN_FRACTION:.0%}."
    )
    coarse = [f for f in fits if f.phi_eps_max > f.eps_lp * 1.1]
    if coarse:
        lines.append(
            f"At {', '.join(str(f.per_side) for f in coarse)} per side the verified phi_eps_max exceeds "
            f"the LP's own by over 10%: truth.lp_resolution = {scenario.truth.lp_resolution} is coarse "
            "for that basis (a finer LP grid fits better and takes longer)."
        )
    return "\n".join(lines)


def plot_fits(path: Path, fits: list[SizeFit], spread: float, scenario: Scenario) -> Path:
    """phi_eps_max / range and L2 against per side (left), control-step time (right, log scale)."""
    sides = [f.per_side for f in fits]
    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.subplots()
    ax.plot(sides, [f.phi_eps_max / spread for f in fits], "o-", color="tab:red", label="phi_eps_max / range")
    ax.plot(sides, [f.l2 / spread for f in fits], "s-", color="tab:blue", label="L2 of the LP fit / range")
    ax.axhline(scenario.basis.auto_target, color="tab:red", ls=":", lw=1, label="auto target")
    ax.set_xlabel("basis centres per side")
    ax.set_ylabel("fraction of phi's range")
    ax.set_ylim(bottom=0)
    right = ax.twinx()
    right.plot(sides, [1e3 * f.step_s for f in fits], "^--", color="0.3", label="control step (ms)")
    right.axhline(1e3 * scenario.basis.auto_step_budget, color="0.3", ls=":", lw=1, label="step budget")
    right.set_yscale("log")
    right.set_ylabel("median control step (ms)")
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + right.get_legend_handles_labels()[1]
    ax.legend(handles, labels, fontsize=8, loc="upper center")
    ax.set_title(f"basis fit: {scenario.field.kind} field, {scenario.robots.count} robots", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def run_basis(scenario: Scenario, sizes: list[int], out: Path, *, base_dir: Path | None = None) -> dict:
    """The table, the figure, and what ``per_side = "auto"`` picks for this scenario."""
    field, spread, fits = basis_table(scenario, sizes, base_dir=base_dir)
    per_side, _, why = choose_per_side(scenario, field)
    table = render_table(fits, spread, scenario)
    out.mkdir(parents=True, exist_ok=True)
    (out / "basis.md").write_text(table + f"\n\nbasis.per_side = auto picks {why}\n")
    return {
        "table": table,
        "auto": per_side,
        "why": why,
        "fits": fits,
        "figure": plot_fits(out / "basis.png", fits, spread, scenario),
        "markdown": out / "basis.md",
    }
