"""rac study algorithms' page: its figures are the runs' (means, medians, who wins), and it says what made it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import SMALL

from world.experiments.algorithms_study import CONDITIONS, Cell, fields, figures_of, stamp, table, winners, write_page
from world.experiments.compare import RunOutcome


def outcome(algorithm: str, seed: int, *, cost: float, l2: float, end: float, converged: bool, cpu: float,
            sent: float, variant: str = "") -> RunOutcome:  # fmt: skip
    metrics = {"cost_ratio": cost, "l2_over_optimal": l2, "end_time": end, "converged": float(converged)}
    costs = {"step_cpu_median_ms": cpu, "bytes_per_tick": sent, "bytes_per_robot": 100 * sent}
    phi_hat = np.full((60, 60), cost)  # on the small scenario's integration grid
    return RunOutcome(
        algorithm, seed, metrics, None, np.zeros((2, 1, 2)), [], [], variant=variant, costs=costs, phi_hat=phi_hat
    )


def cell(field="lamps", condition="no loss") -> Cell:
    runs = []
    for seed in (0, 1):
        runs += [
            outcome("robust", seed, cost=1.03 + seed / 100, l2=1.7, end=39.0, converged=True, cpu=1.2, sent=2700),
            outcome("robust", seed, cost=1.01, l2=0.5, end=35.0, converged=seed == 0, cpu=1.3, sent=2700, variant="l2"),
            outcome("standard", seed, cost=1.5, l2=10.0, end=60.0, converged=False, cpu=1.1, sent=2800),
            outcome("gp", seed, cost=1.02, l2=0.2, end=27.0 + seed, converged=True, cpu=1.0, sent=2900),
            outcome("clairvoyant", seed, cost=1.0, l2=math.nan, end=7.0, converged=True, cpu=0.4, sent=800),
        ]
    return Cell(field, condition, runs, optimal_l2=0.02)


def test_a_cells_figures_are_means_medians_and_counts_of_its_runs():
    f = figures_of(cell(), "robust")
    assert f["runs"] == 2 and f["cost_ratio"] == pytest.approx(1.035) and f["converged"] == 2
    assert f["converge_s"] == 39.0 and f["step_cpu_ms"] == 1.2 and f["bytes_per_tick"] == 2700
    l2 = figures_of(cell(), "robust l2")
    assert l2["converged"] == 1 and l2["converge_s"] == 35.0  # the mean over the runs that converged only
    assert math.isnan(figures_of(cell(), "standard")["converge_s"]) and figures_of(cell(), "nothing")["runs"] == 0


def test_who_wins_is_read_off_the_figures_and_the_clairvoyant_is_not_a_contender():
    cells = [cell(), cell(condition="20% loss")]
    lines = winners(cells)
    assert lines[2] == "| lamps | no loss | robust l2 | gp | gp | gp | robust |"
    assert "- lowest cost: robust l2 in 2 of 2." in lines and "- fewest bytes per tick: robust in 2 of 2." in lines
    rows = table(cells)
    assert rows[2].startswith("| lamps | no loss | robust | 1.035 +- 0.007 | 1.70 | 2/2 | 39.0 | 1.20 | 2,700 |")
    assert "| clairvoyant | 1.000 +- 0.000 | - |" in rows[6]


def test_the_page_says_what_made_it_and_holds_every_cell(tmp_path):
    cells = [cell(f.name, c) for f in fields(None) for c in CONDITIONS]
    info = stamp(["study", "algorithms", "--seeds", "0-1"])
    assert info["command"] == "rac study algorithms --seeds 0-1" and int(info["cores"]) >= 1 and info["cpu"]
    assert info["commit"] != "" and info["date"].endswith("UTC")
    page = write_page(tmp_path, cells, info, seeds=[0, 1], chamber=None, overrides=SMALL).read_text()
    assert f"Written by `rac study algorithms --seeds 0-1` at commit {info['commit']}" in page
    assert "4 robots, a 6 x 6 basis, a 40 s limit" in page and "`--chamber CSV`" in page
    assert page.count("| robust l2 | 1.010 +- 0.000 |") == 3 * 4 and "## Where each method wins" in page
    data = json.loads((tmp_path / "algorithms.json").read_text())
    assert len(data["rows"]) == 3 * 4 * 5 and data["stamp"] == info
    for name in ("algorithms_cost.png", "algorithms_l2.png", "algorithms_estimates_rough.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
