"""Fitting the basis to the field: per size figures, basis.per_side = "auto", and the start-of-run warning."""

from __future__ import annotations

import math

import pytest
from conftest import small_scenario

from agents.geometry import make_region
from world.sim import basis_fit
from world.sim.fields import build_field
from world.sim.resolve import resolve_scenario, start_warning
from world.sim.truth import compute_truth

UNIT = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])


def test_a_finer_basis_fits_the_light_field_better_and_each_step_is_timed():
    s = small_scenario()
    phi = build_field(s.field, UNIT)
    coarse, fine = (basis_fit.fit_size(s, phi, n) for n in (5, 10))
    assert (coarse.m, fine.m) == (25, 100)
    assert fine.phi_eps_max < coarse.phi_eps_max and fine.l2 < coarse.l2
    assert fine.phi_eps_max >= fine.eps_lp  # the robots get the larger of the LP's and the verified error
    # which step is slower is a timing, so it is rac basis's to print, not a test's to assert
    assert 0 < coarse.step_s < 1.0 and 0 < fine.step_s < 1.0


def test_auto_picks_the_smallest_size_under_the_target_within_the_budget():
    s = small_scenario("basis.per_side=auto", "basis.auto_target=0.06", "basis.auto_step_budget=1.0")
    phi = build_field(s.field, UNIT)
    spread = basis_fit.field_range(phi, UNIT)
    per_side, tried, why = basis_fit.choose_per_side(s, phi)
    chosen = next(f for f in tried if f.per_side == per_side)
    assert chosen.phi_eps_max <= 0.06 * spread and str(per_side) in why
    smaller = [f for f in tried if f.per_side < per_side]
    assert smaller and all(f.phi_eps_max > 0.06 * spread for f in smaller)
    assert per_side - 1 in {f.per_side for f in tried} or per_side == basis_fit.AUTO_SIZES[0]  # refined by one
    # a budget no step can meet leaves the smallest size, and says so
    tight = small_scenario("basis.per_side=auto", "basis.auto_target=0.06", "basis.auto_step_budget=1e-9")
    per_side, tried, why = basis_fit.choose_per_side(tight, phi)
    assert per_side == basis_fit.AUTO_SIZES[0] and len(tried) == 1 and "no basis" in why


def test_auto_is_resolved_before_the_run_and_the_robots_get_the_number():
    s = small_scenario("basis.per_side=auto", "basis.auto_target=0.06", "basis.auto_step_budget=1.0")
    truth = compute_truth(s, with_kmeans=False)
    resolved = resolve_scenario(s, truth)
    assert isinstance(resolved.basis.per_side, int) and truth.geometry.basis.nx == resolved.basis.per_side
    assert resolve_scenario(resolved, truth) == resolved


def test_the_warning_says_what_a_poor_fit_does_to_the_dead_zone_and_what_to_try():
    assert basis_fit.basis_warning(0.05, 1.0, per_side=15, dead_zone="verbatim") is None
    text = basis_fit.basis_warning(0.3, 0.95, per_side=15, dead_zone="verbatim")
    assert text.startswith("warning: phi_eps_max = 0.3 is 32% of phi's range (0.95)") and "\n" not in text
    assert "estimate may stay near a_min" in text and "estimator.dead_zone=l2" in text and "rac basis" in text
    assert "does not depend on phi_eps_max" in basis_fit.basis_warning(0.3, 0.95, per_side=15, dead_zone="l2")
    rough = small_scenario("field.kind=rough")
    truth = compute_truth(rough, with_kmeans=False)
    assert "the 6 x 6 basis cannot represent this field" in start_warning(rough, truth)
    assert (
        start_warning(
            small_scenario("basis.per_side=12"), compute_truth(small_scenario("basis.per_side=12"), with_kmeans=False)
        )
        is None
    )


def test_the_step_timer_drives_the_real_core_along_a_tour():
    s = small_scenario()
    from agents.geometry import make_geometry

    g = make_geometry(s)
    seconds = basis_fit.control_step_seconds(s, g, build_field(s.field, g.region), phi_eps_max=0.05, steps=5)
    assert math.isfinite(seconds) and seconds > 0
    points = basis_fit.lattice(g.region, 7)
    assert len(points) == 7 and points[0] == pytest.approx([0.5, 0.5], abs=0.2)


def test_rac_run_and_rac_lockstep_print_the_warning_at_their_start(tmp_path):
    from conftest import SMALL, rac_in_process

    from world.nodes.launcher import Launcher

    lines: list[str] = []
    Launcher(small_scenario("field.kind=rough"), logs_dir=tmp_path, progress=lines.append).prepare()
    assert sum(line.startswith("warning: phi_eps_max") for line in lines) == 1, lines
    args = ["lockstep", "-s", "field.kind=rough", "-s", "run.duration=0.1"]
    for override in SMALL:
        if not override.startswith("run.duration"):
            args += ["-s", override]
    proc = rac_in_process(*args)
    assert proc.returncode in (0, 3), proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if "warning: phi_eps_max" in line]
    assert len(warnings) == 1 and warnings[0].startswith("rac: warning: phi_eps_max = ")
