"""The scenario: defaults, documentation, overrides, and a clear error for every bad value."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import rac_in_process

from protocol.config import load_scenario, replace_in, scenario_to_toml
from protocol.errors import ConfigError

DEFAULT_FILE = Path(__file__).resolve().parents[2] / "world" / "scenarios" / "default.toml"


def test_the_shipped_default_file_documents_exactly_the_defaults():
    assert load_scenario(DEFAULT_FILE) == load_scenario(None)
    text = DEFAULT_FILE.read_text()
    assert scenario_to_toml(load_scenario(None)) in text


def test_written_toml_reads_back_to_the_same_scenario(tmp_path):
    s = load_scenario(None, ["robots.count=7", "field.kind=mixture", "run.algorithm=standard"])
    path = tmp_path / "s.toml"
    path.write_text(scenario_to_toml(s))
    assert load_scenario(path) == s


def test_overrides_parse_as_toml_or_as_bare_strings():
    s = load_scenario(
        None,
        [
            "robots.count=3",
            "run.algorithm=standard",
            "basis.sigma=0.05",
            "region.vertices=[[0,0],[2,0],[2,1],[0,1]]",
            "run.stop_on_convergence=false",
        ],
    )
    assert s.robots.count == 3 and s.run.algorithm == "standard" and s.basis.sigma == 0.05
    assert s.region.vertices[1] == (2.0, 0.0) and s.run.stop_on_convergence is False
    assert replace_in(s, **{"robots.count": 5}).robots.count == 5


@pytest.mark.parametrize(
    "override, message",
    [
        ("robots.count=0", "robots.count: expected a value at least 1, got 0"),
        ("robots.count=2.5", "robots.count: expected an integer, got 2.5"),
        ("robots.count=true", "robots.count: expected an integer, got True"),
        ("robots.cout=3", "robots.cout: expected one of the keys count, initial, positions, got an unknown key"),
        ("nothing.here=1", "nothing: expected one of the keys"),
        ("run.algorithm=3", "run.algorithm: expected a string, got 3"),  # an unknown name: agents.plugins
        ("algorithm.params=3", "algorithm.params: expected a table, got 3"),
        ("run.dt=0", "run.dt: expected a value at least 0.001, got 0"),
        ("run.dt=nan", "run.dt: expected a finite number, got nan"),
        ("run.seed=-1", "run.seed: expected a value at least 0, got -1"),
        ("run=3", "run: expected a table, got 3"),
        ("estimator.a_max=0.0001", "estimator.a_max: expected a value above estimator.a_min = 0.001, got 0.0001"),
        (
            "estimator.dead_zone=maybe",
            "estimator.dead_zone: expected one of 'verbatim', 'safe', 'l2', 'leakage', 'off', got 'maybe'",
        ),
        ("estimator.leakage=-0.1", "estimator.leakage: expected a value at least 0, got -0.1"),
        ("truth.kmeans_budget_s=-1", "truth.kmeans_budget_s: expected a value at least 0, got -1"),
        ("basis.per_side=0", "basis.per_side: expected 'auto' or an integer from 1 to 60, got 0"),
        ("basis.per_side=61", "basis.per_side: expected 'auto' or an integer from 1 to 60, got 61"),
        ("basis.per_side=fine", "basis.per_side: expected an integer or one of 'auto', got 'fine'"),
        ("basis.auto_target=1.5", "basis.auto_target: expected a value below 1, got 1.5"),
        ("basis.auto_step_budget=0", "basis.auto_step_budget: expected a value above 0, got 0"),
        ("field.rough.hurst=1", "field.rough.hurst: expected a value below 1, got 1"),
        ("field.rough.resolution=4", "field.rough.resolution: expected a value at least 8, got 4"),
        ("field.rough.seed=-2", "field.rough.seed: expected a value at least 0, got -2"),
        ("estimator.phi_eps_max=-1", "estimator.phi_eps_max: expected 'auto' or a number at least 0, got -1.0"),
        ("basis.sigma=-0.1", "basis.sigma: expected 'auto' or a positive number, got -0.1"),
        ("basis.sigma=wide", "basis.sigma: expected a number or one of 'auto', got 'wide'"),
        ("region.vertices=[[0,0],[1,1],[1,0]]", "region.vertices: expected a convex polygon"),
        ("region.vertices=[[0,0],[1,0]]", "region.vertices: expected a convex polygon of 3 or more"),
        ("region.vertices=[[0,0,0],[1,0],[1,1]]", "region.vertices[0]: expected a list of 2"),
        ("robots.initial=positions", "robots.positions: expected 10 positions (robots.count), got 0"),
        ("field.kind=raster", "field.path: expected a file path when field.kind = 'raster', got ''"),
        ("field.lamps=[]", "field.lamps: expected at least one lamp, got []"),
        ("field.lamps=[{position=[0.1,0.2],power=-1}]", "field.lamps[0].power: expected a value above 0, got -1"),
        ("field.lamps=[{position=[0.1,0.2],colour=1}]", "field.lamps[0].colour: expected one of the keys"),
        ("field.select=['condition']", "field.select[0]: expected 'column=value', got 'condition'"),
        ("field.extent=[1,0,0,1]", "field.extent: expected empty or (xmin, xmax, ymin, ymax) with min < max"),
        ("field.floor=1.5", "field.floor: expected a value below 1, got 1.5"),
        ("run.duration=0.01", "run.dt: expected a tick no longer than run.duration = 0.01, got 0.05"),
        (
            "region.vertices=[[0,0],[1e308,0],[0,1e308]]",
            "region.vertices[1]: expected coordinates within +-1e+06, got [1e+308, 0.0]",
        ),
        ("control.tdma_period=1e-12", "control.tdma_period: expected a period at least run.dt = 0.05, got 1e-12"),
        ("run.dt=1e-9", "run.dt: expected a value at least 0.001, got 1e-09"),
        ("sensor.noise_std=1e300", "sensor.noise_std: expected a value at most 1000.0, got 1e+300"),
        ("clocks.drift_ppm_max=1e12", "clocks.drift_ppm_max: expected a value at most 100000.0, got 1000000000000.0"),
        (
            "clocks.drifts_ppm=[0,0,0,-2e6,0,0,0,0,0,0]",
            "clocks.drifts_ppm[3]: expected a drift within +-100000 ppm, got -2000000.0",
        ),
        (
            "basis.sigma=1e-300",
            "basis.sigma: expected 'auto' or a number from 0.001 to 10 (0.001 to 10 times Q's width), got 1e-300",
        ),
        ("basis.sigma=1e300", "basis.sigma: expected 'auto' or a number from 0.001 to 10"),
        ("robots.count", "robots.count: expected an override of the form key.sub=value, got 'robots.count'"),
        ("=3", "=3: expected an override of the form key.sub=value"),
    ],
)
def test_bad_values_name_the_key_what_was_expected_and_what_was_given(override, message):
    with pytest.raises(ConfigError) as info:
        load_scenario(None, [override])
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="expected a readable scenario file, got No such file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nseed = 1")
    with pytest.raises(ConfigError, match="expected valid TOML"):
        load_scenario(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[robots]\ncount = 3\nspeed = 2\n")
    with pytest.raises(ConfigError, match="robots.speed: expected one of the keys"):
        load_scenario(unknown)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"[run]\nname = '\xd0('\n")
    with pytest.raises(ConfigError, match=r"expected a UTF-8 TOML file, got byte 14 is not UTF-8"):
        load_scenario(binary)
    with pytest.raises(ConfigError, match=r"got a character device, not a regular file"):
        load_scenario("/dev/zero")  # endless: read no further than the limit
    large = tmp_path / "large.toml"
    large.write_text("# " + "x" * (1 << 20) + "\n")
    with pytest.raises(ConfigError, match="at most 1 MiB"):
        load_scenario(large)


def test_the_cli_reports_bad_input_with_status_2_and_no_traceback():
    proc = rac_in_process("config", "-s", "robots.count=0")
    assert proc.returncode == 2
    assert proc.stderr.strip() == "rac: error: robots.count: expected a value at least 1, got 0"
    assert "Traceback" not in proc.stderr
    proc = rac_in_process("config", "/nonexistent/scenario.toml")
    assert proc.returncode == 2 and "expected a readable scenario file" in proc.stderr


def test_the_cli_prints_the_resolved_scenario():
    proc = rac_in_process("config", "--bare", "-s", "robots.count=4")
    assert proc.returncode == 0
    assert "count = 4" in proc.stdout and "#" not in proc.stdout
