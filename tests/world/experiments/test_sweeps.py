"""Sweeps: grids, Wilson intervals, the analytic flood-miss probability, and a small sweep end to end."""

from __future__ import annotations

import json
import math

import pytest
from conftest import small_scenario

from protocol.errors import ConfigError
from world.experiments.sweep_figures import flood_miss_probability
from world.experiments.sweeps import graph_diameter, grid, parse_axis, run_sweep, summarize, wilson, write_sweep


def test_axes_parse_as_toml_values():
    axis = parse_axis("faults.loss_rate=0,0.1,0.25")
    assert axis.key == "faults.loss_rate" and axis.values == (0, 0.1, 0.25)
    assert parse_axis("faults.loss=bernoulli,gilbert").values == ("bernoulli", "gilbert")
    with pytest.raises(ConfigError, match="expected an override of the form key.sub=value"):
        parse_axis("faults.loss_rate")
    assert grid([parse_axis("a=1,2"), parse_axis("b=x,y")]) == [
        {"a": 1, "b": "x"},
        {"a": 1, "b": "y"},
        {"a": 2, "b": "x"},
        {"a": 2, "b": "y"},
    ]


def test_wilson_interval_brackets_the_proportion_and_narrows_with_trials():
    lo, hi = wilson(5, 10)
    assert lo < 0.5 < hi
    lo2, hi2 = wilson(50, 100)
    assert hi2 - lo2 < hi - lo
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    assert wilson(10, 10)[0] == pytest.approx(0.7225, abs=1e-3)  # the textbook value for 10 of 10


def test_analytic_flood_miss_probability():
    assert flood_miss_probability(0.0, 10, 5) == 0.0
    assert flood_miss_probability(1.0, 10, 5) == 1.0
    # P(Bin(3, 0.5) < 2) = P(0) + P(1) = (1 + 3) / 8
    assert flood_miss_probability(0.5, 3, 2) == pytest.approx(0.5)
    assert graph_diameter({0: (1,), 1: (0, 2), 2: (1,)}) == 2
    assert graph_diameter({0: (1,), 1: (0,), 2: ()}) is None  # not connected


def test_a_small_sweep_writes_every_output(tmp_path):
    scenario = small_scenario("faults.loss=bernoulli", "faults.active_until=10", "run.duration=30")
    axes = [parse_axis("faults.loss_rate=0,0.5")]
    rows = run_sweep(scenario, axes, [0, 1], workers=1, show_progress=False)
    assert len(rows) == 4
    assert {r["faults.loss_rate"] for r in rows} == {0, 0.5}
    lossless = [r for r in rows if r["faults.loss_rate"] == 0]
    assert all(r["messages_lost"] == 0 for r in lossless)
    assert all(r["messages_lost"] > 0 for r in rows if r["faults.loss_rate"] == 0.5)
    summary = summarize(rows, ["faults.loss_rate"])
    assert {s["runs"] for s in summary} == {2}
    assert summary[0]["check:neighbours-only"]["valid"] == 2
    result = write_sweep(tmp_path, "loss", rows, ["faults.loss_rate"], n_periods=4)
    for key in ("csv", "json", "md", "curves"):
        assert result["paths"][key].stat().st_size > 0
    data = json.loads((tmp_path / "loss.json").read_text())
    assert len(data["runs"]) == 4 and not any(
        isinstance(v, float) and math.isnan(v) for r in data["runs"] for v in r.values()
    )
    assert "| faults.loss_rate | runs |" in result["table"]


def test_axes_of_tables_group_and_print(tmp_path):
    rows = [
        {"seed": 0, "faults.partitions": (), "check:x": "true"},
        {"seed": 1, "faults.partitions": ({"kind": "bisection", "start": 1.0, "end": 2.0},), "check:x": "false"},
    ]
    summary = summarize(rows, ["faults.partitions"])
    assert [s["faults.partitions"] for s in summary] == ["none", '[{"end":2.0,"kind":"bisection","start":1.0}]']
    result = write_sweep(tmp_path, "part", rows, ["faults.partitions"])
    assert "bisection" in result["table"]
