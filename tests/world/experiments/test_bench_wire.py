"""``rac bench wire`` measures the records a robot really decodes: the scenario's sizes, the wire's bytes."""

from __future__ import annotations

from protocol.config import replace_in
from protocol.scenario import Scenario
from world.experiments.bench import bench_wire


def test_the_wire_benchmark_measures_the_scenarios_own_records():
    scenario = replace_in(Scenario(), **{"robots.count": 5, "basis.per_side": 4})
    figures = bench_wire(scenario, repeats=20)
    assert (figures["robots"], figures["m"]) == (5, 16)
    assert 16 * 8 * 4 / 3 < figures["state_bytes"] < 16 * 8 * 4 / 3 + 400  # a_hat's base64 and the fields
    timings = ("decode_state_us", "decode_observation_us", "encode_state_us", "encode_command_us")
    assert all(figures[k] > 0 for k in timings) and figures["reference_cholesky_ms"] > 0
