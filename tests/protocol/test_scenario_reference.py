"""docs/scenarios.md is what ``rac config --reference`` prints from the scenario's own definitions."""

from __future__ import annotations

from pathlib import Path

from conftest import rac_in_process

from protocol.config import load_scenario, scenario_to_dict
from protocol.scenario_reference import UNITS, reference_markdown

PAGE = Path(__file__).resolve().parents[2] / "docs" / "scenarios.md"


def _keys(table: dict, prefix: str = "") -> set[str]:
    out = set()
    for name, value in table.items():
        out.add(f"{prefix}{name}")
        if isinstance(value, dict):
            out |= _keys(value, f"{prefix}{name}.")
    return out


def test_the_page_is_what_the_command_prints():
    done = rac_in_process("config", "--reference")
    assert done.returncode == 0 and done.stdout == reference_markdown()
    assert PAGE.read_text() == done.stdout, (
        "docs/scenarios.md is out of date: rac config --reference > docs/scenarios.md"
    )


def test_every_key_of_the_scenario_is_on_the_page_and_every_unit_names_a_key():
    page = PAGE.read_text()
    keys = _keys(scenario_to_dict(load_scenario(None)))
    missing = sorted(k for k in keys if "." in k and f"`{k}`" not in page)  # a table is a heading: ## [run]
    assert not missing, missing
    assert all(f"`{key}`" in page for key in UNITS)  # a unit for a key that no longer exists is a stale one
