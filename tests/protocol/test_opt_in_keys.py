"""Opt-in scenario keys (``doc(..., opt_in=True)``): documented in the TOML, but left out of the scenario's
tables while at their default, so a run that does not use the option writes the scenario it wrote before."""

from __future__ import annotations

from protocol.config import load_scenario, scenario_from_dict, scenario_to_dict, scenario_to_json, scenario_to_toml


def test_an_opt_in_key_at_its_default_is_left_out_and_read_back_as_the_default():
    s = load_scenario(None)
    table = scenario_to_dict(s)
    assert "consensus_weights" not in table["estimator"] and "zeta" in table["estimator"]
    assert "consensus_weights" not in scenario_to_json(s)
    assert scenario_from_dict(table) == s
    assert 'consensus_weights = "edge"' in scenario_to_toml(s)  # rac config still documents it


def test_an_opt_in_key_that_is_set_is_written_and_reads_back():
    s = load_scenario(None, ["estimator.consensus_weights=perimeter"])
    table = scenario_to_dict(s)
    assert table["estimator"]["consensus_weights"] == "perimeter"
    assert scenario_from_dict(table) == s and scenario_from_dict(table) != load_scenario(None)
