"""network.speedup = "auto": the choice from measured costs, and the lease that grows with the team."""

from __future__ import annotations

from dataclasses import replace

import pytest
from conftest import small_scenario

from protocol.config import load_scenario
from protocol.errors import ConfigError
from protocol.lifecycle import LEASE_ENV, lease_for, session_lease
from world.nodes.speedup import UTILISATION, Costs, choose_speedup, messages_per_tick


def costs(robots: int, *, step_ms: float = 1.0, world_ms: float = 5.0, cores: int = 2) -> Costs:
    return Costs(robots=robots, cores=cores, dt=0.05, step_ms=step_ms, world_ms=world_ms)


def test_the_speedup_is_the_one_that_fills_the_planned_share_of_the_cores():
    from world.nodes.speedup import IDLE_CORES_PER_ROBOT, MESSAGE_MS, RUNTIME_MS_PER_TICK

    c = costs(100, step_ms=0.6, world_ms=25.0)
    speedup, why = choose_speedup(c)
    per_tick = 100 * (0.6 + RUNTIME_MS_PER_TICK) + 25.0 + messages_per_tick(100) * MESSAGE_MS
    used = speedup / c.dt * per_tick / 1e3 + 100 * IDLE_CORES_PER_ROBOT  # cores busy at that speed-up
    assert used == pytest.approx(c.cores * UTILISATION, rel=0.05)
    assert "100 robots" in why and "2 cores" in why


def test_it_never_runs_faster_than_real_time_and_slows_with_the_team_and_the_step():
    assert choose_speedup(costs(2))[0] == 1.0
    assert "real time" in choose_speedup(costs(2))[1]
    assert choose_speedup(costs(100))[0] < choose_speedup(costs(50))[0] < choose_speedup(costs(25))[0]
    assert choose_speedup(costs(50, step_ms=3.0))[0] < choose_speedup(costs(50))[0]
    assert choose_speedup(costs(50, cores=8))[0] > choose_speedup(costs(50))[0]
    assert choose_speedup(costs(5000))[0] == 0.01  # a floor, not zero or negative


def test_cached_costs_follow_the_host_speed_that_the_probes_measure():
    from world.nodes.speedup import SLOWDOWN_RANGE, host_slowdown

    c = replace(costs(50), probe_ms=10.0)
    assert host_slowdown(c, None) == host_slowdown(costs(50), 20.0) == 1.0  # either probe unknown
    assert host_slowdown(c, 15.0) == pytest.approx(1.5)
    assert host_slowdown(c, 1000.0) == SLOWDOWN_RANGE[1] and host_slowdown(c, 0.1) == SLOWDOWN_RANGE[0]
    same, why = choose_speedup(c, 10.0)
    assert (same, why) == choose_speedup(c) and "host's speed" not in why
    slower, why = choose_speedup(c, 20.0)  # the same work takes twice the CPU now: a little under half
    assert 0.4 * same < slower <= same / 2 + 0.005 and "x 2.00 for this host's speed now" in why
    assert choose_speedup(c, 5.0)[0] > same


def test_the_cores_the_hypervisor_steals_are_not_planned_with():
    from world.nodes.speedup import STEAL_MAX

    c = costs(50)
    none, why = choose_speedup(c)
    assert choose_speedup(c, steal=None) == choose_speedup(c, steal=0.0) == (none, why) and "stealing" not in why
    third, why = choose_speedup(c, steal=1 / 3)  # two thirds of the cores left: about two thirds the speed-up
    assert 0.6 * none <= third <= 0.7 * none and "stealing 33% of the CPU, so 1.33 cores" in why
    assert choose_speedup(c, steal=0.99) == choose_speedup(c, steal=STEAL_MAX)  # a moment's figure is capped
    assert choose_speedup(c, steal=-0.5) == (none, choose_speedup(c)[1])


def test_a_cached_calibration_without_a_probe_reads_with_none():
    from protocol.wire import decode
    from world.nodes.speedup import Costs

    old = decode(Costs, b'{"robots": 10, "cores": 2, "dt": 0.05, "step_ms": 1.0, "world_ms": 6.0}')
    assert old.probe_ms == 0 and choose_speedup(old, 30.0) == choose_speedup(old)


def test_auto_is_a_valid_setting_and_the_world_refuses_it_unresolved():
    from world.nodes.world_process import WorldProcess
    from world.sim.truth import compute_truth

    s = small_scenario("network.speedup=auto")
    assert s.network.speedup == "auto"
    with pytest.raises(ConfigError, match="network.speedup"):
        WorldProcess(s, compute_truth(s), transport=None, keys=None)
    with pytest.raises(ConfigError, match="above 0 or one of 'auto'"):
        load_scenario(None, ["network.speedup=0"])


def test_the_lease_grows_with_the_team_and_the_environment_sets_it(monkeypatch):
    assert lease_for(10) == lease_for(25) == 1.0
    assert lease_for(100) == 4.0
    monkeypatch.setenv(LEASE_ENV, "4")
    assert session_lease() == 4.0
    for bad, expected in (("nonsense", 1.0), ("inf", 1.0), ("1e9", 60.0), ("0", 0.2)):
        monkeypatch.setenv(LEASE_ENV, bad)
        assert session_lease() == expected


def test_the_calibration_runs_once_and_a_damaged_cache_entry_is_measured_again(tmp_path):
    from protocol.config import scenario_to_toml
    from world.nodes.speedup import calibration_cache, measure_costs

    scenario = tmp_path / "small.toml"
    toml = scenario_to_toml(small_scenario("network.speedup=auto"))
    scenario.write_text(toml)
    cache = calibration_cache(toml, tmp_path / "cache")
    cache.parent.mkdir()
    cache.write_text('{"robots": "many"')  # damaged
    measured, cached = measure_costs(scenario, cache=cache)
    assert not cached and measured.robots == 4 and measured.step_ms > 0 and measured.cores >= 1
    assert measured.probe_ms > 0  # the host's speed then, for the launches that read this entry
    again, cached = measure_costs(scenario, cache=cache)
    assert cached and again == measured
    assert calibration_cache(toml + "# another scenario\n", tmp_path) != cache


@pytest.mark.parametrize(
    "content", [b"", b"5", b"[" * 100_000, b'{"robots": "many"}', b"\xff\xfe", b'{"robots": 4}', b"null"]
)
def test_a_damaged_cache_entry_reads_as_none(tmp_path, content):
    from world.nodes.speedup import read_cached

    (tmp_path / "c.json").write_bytes(content)
    assert read_cached(tmp_path / "c.json") is None
    assert read_cached(tmp_path / "missing.json") is None
