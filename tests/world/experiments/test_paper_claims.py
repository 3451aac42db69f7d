"""The paper's claims, each tested where it could fail.

- Theorem 1's limits (15) and (16) on runs that go to a fixed horizon (``run.stop_on_convergence = false``):
  the stopping rule ends a run once both are below 0.005, so a stopped run says nothing about them. The
  same check is shown failing on a planted spread that settles above zero, as it does with no dead zone on a
  field the basis cannot represent (0.02 to 0.03 in rac compare --estimators).
- Bound (17) where it is informative (a field the basis represents, so phi_eps_max is about 0), and said to
  be vacuous where it is (the default field: above the largest error the box allows).
- The comparison on the default scenario, seeds 0-2 (slow: 9 full lockstep runs on two workers, about 75 CPU
  s): its claims other than the one the stopping rule implies. ``rac compare`` runs seeds 0-4 by default
  (the README's table) and exits 1 when a claim fails; seeds 3 and 4 add about 50 CPU s, a fifth of the suite.

Eq 12 against the paper's formula, the dead zone near its threshold with adversarial phi_eps, and eq 8 against
brute-force integrals are in tests/agents (test_dead_zone.py, test_estimator.py).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import SMALL, small_scenario

from agents.basis import make_basis
from protocol.config import load_scenario
from protocol.flooding import Mode
from world.analysis.checkers import run_checks
from world.experiments.compare import claims, run_comparison
from world.experiments.runs import lockstep_run
from world.sim.truth import compute_truth

HORIZON = ["run.stop_on_convergence=false", "run.duration=40.0"]


def representable_field(per_side: int = 6, seed: int = 0) -> list[str]:
    """Overrides for a mixture with one bump of the basis's own width on every basis centre (weights in
    [0.3, 1]) and a floor of 1e-6: phi = K^T a up to 1e-6, with a inside [a_min, a_max]^m."""
    basis = make_basis((0, 1, 0, 1), per_side, "auto")
    weights = np.random.default_rng(seed).uniform(0.3, 1.0, basis.m)
    bumps = ",".join(
        f"{{mean=[{x},{y}],sigma={basis.sigma},weight={w:.4f}}}" for (x, y), w in zip(basis.centres, weights)
    )
    return ["field.kind=mixture", "field.floor=1e-6", f"field.components=[{bumps}]"]


def run_to_horizon(*overrides: str):
    scenario = small_scenario(*HORIZON, *overrides)
    truth = compute_truth(scenario)
    result, log = lockstep_run(scenario, truth)
    return result, log, truth


@pytest.fixture(scope="module")
def lamps():
    return run_to_horizon("run.duration=30.0")


@pytest.fixture(scope="module")
def representable():
    return run_to_horizon(*representable_field())


def settles(result, values: list[float], *, tol: float) -> tuple[bool, str]:
    """A limit claim at a fixed horizon: once every robot covers, the quantity ends below ``tol`` and its
    largest value over the last quarter of the cover phase is below a tenth of its largest over the first."""
    t = np.array([s.t for s in result.samples])
    v = np.array(values, dtype=float)
    covering = np.array([bool(np.all(s.modes[s.alive] == Mode.COVER)) for s in result.samples])
    start = t[np.argmax(covering)] if covering.any() else t[-1]
    span = t[-1] - start
    first = v[(t >= start) & (t <= start + span / 4)]
    last = v[t >= t[-1] - span / 4]
    ok = bool(covering[-1] and span > 0 and v[-1] < tol and last.max() < first.max() / 10)
    return ok, f"cover from {start:.1f} s; first quarter max {first.max():.3g}, last {last.max():.3g}, end {v[-1]:.3g}"


def test_positions_converge_to_their_estimated_centroids_at_a_fixed_horizon(lamps):
    """(15): lim |p_i - C_hat_i| = 0, far below the stopping rule's 0.005."""
    result, _, _ = lamps
    assert result.end_time == pytest.approx(30.0) and not result.converged  # nothing stopped it
    ok, how = settles(result, [float(np.nanmax(s.centroid_error)) for s in result.samples], tol=1e-4)
    assert ok, how


def test_parameters_reach_consensus_at_a_fixed_horizon(lamps, representable):
    """(16): lim |a_i - a_j| = 0 (printed as t -> 0; t -> infinity is meant)."""
    for (result, _, _), tol in ((lamps, 1e-4), (representable, 2e-3)):
        ok, how = settles(result, [s.consensus for s in result.samples], tol=tol)
        assert ok, how


def test_the_consensus_check_fails_on_a_spread_that_settles_above_zero(lamps):
    """What no dead zone does on a field the basis cannot represent: each robot's path fit pulls against the
    consensus term and the spread settles at about 0.02. Planted on the lamps run, the check says no."""
    result, _, _ = lamps
    t = np.array([s.t for s in result.samples])
    planted = [max(s.consensus, 0.02 + 0.3 * np.exp(-ti / 3)) for s, ti in zip(result.samples, t)]
    ok, how = settles(result, planted, tol=1e-3)
    assert not ok, how
    ok, how = settles(result, [0.3 * np.exp(-ti / 3) for ti in t], tol=1e-3)  # and yes to one that decays
    assert ok, how


def test_bound_17_holds_where_it_is_informative(representable):
    result, log, truth = representable
    assert truth.optimal.phi_eps_max < 1e-5
    (verdict,) = run_checks(log, only=["bound-17"])
    assert verdict.status == "true", verdict.detail
    assert not verdict.stats["vacuous"], verdict.stats
    assert verdict.stats["bound"] < 0.1 * verdict.stats["largest_possible"]
    final = result.samples[-1]
    assert np.nanmax(final.param_error) <= final.bound


def test_bound_17_is_called_vacuous_where_it_is(lamps):
    """On the light field the bound is above the largest error the box allows (the spectrum of sum_i Lambda_i
    has weak directions: rac compare draws it)."""
    _, log, _ = lamps
    (verdict,) = run_checks(log, only=["bound-17"])
    assert verdict.status == "true" and verdict.stats["vacuous"], verdict.stats
    assert "vacuous" in verdict.detail


@pytest.mark.slow
def test_the_papers_claims_hold_on_the_default_scenario():
    truth, outcomes = run_comparison(load_scenario(None), [0, 1, 2], workers=2)
    found = claims(truth, outcomes)
    assert len(found) == 5
    # "max |p_i - C_hat_i| <= 0.01 and spread <= 0.01" follows from the stopping rule (both below 0.005 for
    # 1 s); (15) and (16) are tested at a fixed horizon above
    failed = [f"{c.text}: {c.value}" for c in found if not c.holds and "C_hat" not in c.text]
    assert not failed, failed


def test_rac_compare_refuses_an_unwritable_out_before_it_runs(tmp_path, capsys):
    from world import cli

    (tmp_path / "file").write_text("not a folder")
    assert cli.main(["compare", "--seeds", "0", "--out", str(tmp_path / "file" / "compare")]) == 2
    printed = capsys.readouterr()
    assert printed.err.startswith("rac: error: --out: expected a folder this user can write, got "), printed.err
    assert printed.out == ""  # no run was made


def test_rac_compare_writes_figures_table_and_data(tmp_path):
    args = [
        sys.executable,
        "-m",
        "world.cli",
        "compare",
        "--seeds",
        "0",
        "--workers",
        "1",
        "--out",
        str(tmp_path),
        "--estimators",
        "verbatim,l2",
    ]
    for override in SMALL:
        args += ["-s", override]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr  # 1: a claim failed on this toy scenario, still written
    for name in (
        "fig3_weighting_functions.png",
        "fig4_trajectories.png",
        "fig_bound_eigenvalues.png",
        "metrics.md",
        "metrics.csv",
        "metrics.json",
        "estimators.md",
        "estimators.json",
        "fig_estimators.png",
        "fig_estimators_fields.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "fig3_weighting_functions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / "metrics.md").read_text()
    assert "| cost / k-means optimum |" in table and "robust" in table and "## Claims" in table
    assert "Bound (17), robust runs:" in table and "x the true error" in table
    estimators = (tmp_path / "estimators.md").read_text()
    for row in ("| verbatim |", "| l2 |", "| standard |", "| clairvoyant |"):
        assert row in estimators, estimators
    # the paper's runs are written as without --estimators: three, one per algorithm
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 4
