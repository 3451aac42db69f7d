"""``rac study scale``: one run's critical path and figures, the extrapolation, and the written study, on
tiny scenarios."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import small_scenario

from protocol.config import replace_in
from world.experiments.runs import lockstep_run
from world.experiments.scale import (
    SEGMENTS,
    VARIANTS,
    critical_path,
    extrapolated_time,
    first_below,
    phase_starts,
    run_scale,
    scale_row,
    write_scale,
)
from world.sim.truth import compute_truth


@pytest.fixture(scope="module")
def small_row():
    scenario = small_scenario("run.duration=40.0")
    truth = compute_truth(scenario)
    result, run = lockstep_run(scenario, truth)
    return scale_row(run, result, kmeans_cost=truth.kmeans_cost), scenario


def test_the_critical_path_adds_up_to_the_time_to_converge(small_row):
    row, scenario = small_row
    assert row["converged"] and row["t_converge"] == row["end"]
    assert sum(row[k] for k in SEGMENTS) == pytest.approx(row["t_converge"], abs=1e-9)
    dt, n_T = scenario.run.dt, 4 * scenario.control.tdma_period
    assert row["n_T"] == n_T and abs(row["wait"] - n_T) <= dt + 1e-9  # everyone waits n T after planning
    assert 0 <= row["flood"] and row["flood_latency_max"] <= n_T + dt
    assert 1 <= row["hops"] <= 3 and row["flood_latency_max"] <= row["hops"] * scenario.control.tdma_period + dt
    assert row["t_all_explore"] <= row["t_last_plan"] <= row["t_last_tour_start"] <= row["t_all_cover"]
    assert row["t_all_cover"] <= row["t_positions"] <= row["t_converge"]
    assert row["t_consensus"] <= row["t_converge"] and row["t_converge_extrapolated"] == row["t_converge"]
    assert row["check:reach-cover"] == "true" and row["check:tours-cover-centres"] == "true"
    assert len(row["spread_t"]) == len(row["spread"]) > 10 and row["spread"][-1] < 0.005
    assert 0.9 < row["cost_ratio_kmeans"] < 1.5 and row["l2"] > 0


def test_a_phase_left_on_the_step_it_began_still_has_its_start():
    intervals = [
        (0.0, 1.5, "partition"),
        (1.5, 1.5, "stopped"),
        (1.5, 3.5, "wait"),
        (3.5, 5.0, "tour"),
        (5.0, 9.0, "cover"),
    ]
    assert phase_starts(intervals) == {"partition": 0.0, "stopped": 1.5, "wait": 1.5, "tour": 3.5, "cover": 5.0}
    path = critical_path(
        [phase_starts(intervals), {"stopped": 2.0, "wait": 2.5, "tour": 4.5, "cover": 6.0}],
        n_T=2.0,
        end=9.0,
        converged=False,
    )
    assert (path["partition"], path["flood"], path["wait"], path["tours"], path["settle"]) == (2.0, 0.5, 2.0, 1.5, 3.0)
    assert math.isnan(path["t_converge"])
    never = critical_path([phase_starts(intervals), {"partition": 0.0}], n_T=2.0, end=9.0, converged=False)
    assert math.isnan(never["t_all_cover"]) and math.isnan(never["settle"])


def test_settling_is_for_good_and_the_extrapolation_follows_an_exponential():
    t = np.arange(0.0, 10.0)
    assert first_below(t, np.array([1, 0.1, 0.1, 1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]), 0.5, after=0.0) == 4.0
    assert math.isnan(first_below(t, np.ones(10), 0.5, after=0.0))
    t = np.arange(0.0, 100.0)
    spread = 0.3 * np.exp(-0.05 * (t - 20.0))
    spread[:20] = 0.0  # before all-cover the parameters are all a_min: a spread of 0 that means nothing
    expected = 20.0 + math.log(0.3 / 0.005) / 0.05
    assert extrapolated_time(t, spread, 0.005, after=20.0) == pytest.approx(expected, rel=1e-9)
    assert math.isnan(extrapolated_time(t, np.full(100, 0.3), 0.005, after=20.0))  # not decaying


def test_the_variants_set_only_their_own_keys():
    s = small_scenario("robots.count=40")
    assert VARIANTS["default"].overrides(s) == {}
    assert VARIANTS["perimeter"].overrides(s) == {"estimator.consensus_weights": "perimeter"}
    assert VARIANTS["zeta"].overrides(s) == {"estimator.zeta": pytest.approx(10.0)}  # 5 sqrt(40 / 10)
    assert VARIANTS["zeta"].overrides(replace_in(s, **{"robots.count": 10})) == {"estimator.zeta": 5.0}


@pytest.mark.slow
def test_the_study_writes_its_tables_and_figure(tmp_path):
    rows = run_scale(
        small_scenario(),
        robots=[3, 4],
        seeds=[0],
        variants=["default", "perimeter"],
        workers=1,
        cap_base=30.0,
        cap_per_robot=2.0,
        show_progress=False,
    )
    assert [(r["n"], r["variant"]) for r in rows] == [
        (3, "default"),
        (3, "perimeter"),
        (4, "default"),
        (4, "perimeter"),
    ]
    assert {r["duration"] for r in rows} == {36.0, 38.0}
    assert {r["consensus_weights"] for r in rows} == {"edge", "perimeter"}
    result = write_scale(tmp_path, rows, minutes=0.5)
    assert all(p.exists() for p in result["paths"].values())
    assert "## Time to converge" in (tmp_path / "scale.md").read_text()
    stored = json.loads((tmp_path / "scale.json").read_text())
    assert len(stored["runs"]) == 4 and {s["variant"] for s in stored["summary"]} == {"default", "perimeter"}


def test_the_command_refuses_bad_counts_and_unknown_variants(capsys):
    from protocol.lifecycle import ExitStatus
    from world.cli import main

    assert main(["study", "scale", "--robots", "ten"]) == ExitStatus.USAGE
    assert "--robots: expected team sizes from 1 to 1000 like 0-4 or 0,2,5, got 'ten'" in capsys.readouterr().err
    assert main(["study", "scale", "--robots", "4", "--variants", "default,faster"]) == ExitStatus.USAGE
    assert "--variants: expected variants among default, perimeter, zeta, got faster" in capsys.readouterr().err
