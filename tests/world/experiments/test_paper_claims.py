"""The paper's comparison on the default scenario (10 robots, 15 x 15 basis, the light field), seeds 0-4.

This is the suite's longest test (15 full lockstep runs on two workers, about two minutes here).
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import SMALL

from protocol.config import load_scenario
from world.experiments.compare import claims, run_comparison


@pytest.mark.slow
def test_the_papers_claims_hold_on_the_default_scenario():
    truth, outcomes = run_comparison(load_scenario(None), [0, 1, 2, 3, 4], workers=2)
    found = claims(truth, outcomes)
    assert len(found) == 5
    failed = [f"{c.text}: {c.value}" for c in found if not c.holds]
    assert not failed, failed


def test_rac_compare_writes_figures_table_and_data(tmp_path):
    args = [sys.executable, "-m", "world.cli", "compare", "--seeds", "0", "--workers", "1", "--out", str(tmp_path)]
    for override in SMALL:
        args += ["-s", override]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr  # 1: a claim failed on this toy scenario, still written
    for name in ("fig3_weighting_functions.png", "fig4_trajectories.png", "metrics.md", "metrics.csv",
                 "metrics.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert (tmp_path / "fig3_weighting_functions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / "metrics.md").read_text()
    assert "| cost / k-means optimum |" in table and "robust" in table and "## Claims" in table
