"""Ground truth: the L-infinity LP (eq 5), k-means, the cost (eq 2) and bound (17)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import small_scenario
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.geometry import make_geometry
from world.sim.bound import theorem_bound
from world.sim.fields import build_field
from world.sim.truth import (
    cached_kmeans,
    coverage_cost,
    nearest_centre,
    sample_points,
    solve_linf_lp,
    unique_rows,
    weighted_kmeans,
)


@pytest.fixture(scope="module")
def lp():
    s = small_scenario()
    g = make_geometry(s)
    field = build_field(s.field, g.region)
    a, eps = solve_linf_lp(g.basis, field, g.region, a_min=1e-3, a_max=1.0, resolution=30)
    return g, field, a, eps


def test_lp_optimum_is_feasible_and_its_objective_is_the_max_error(lp):
    g, field, a, eps = lp
    assert np.all(a >= 1e-3) and np.all(a <= 1.0)
    pts = sample_points(g.region, 30)
    err = g.basis.value(pts, a) - field(pts)
    assert np.abs(err).max() == pytest.approx(eps, rel=1e-6)
    assert -err.min() == pytest.approx(eps, rel=1e-3) and err.max() == pytest.approx(eps, rel=1e-3)  # equi-ripple


def test_lp_optimum_is_no_worse_than_any_perturbed_solution(lp):
    g, field, a, eps = lp
    pts = sample_points(g.region, 30)
    rng = np.random.default_rng(0)
    for scale in (1e-4, 1e-3, 1e-2, 1e-1):
        for _ in range(20):
            b = np.clip(a + rng.normal(0, scale, a.size), 1e-3, 1.0)
            assert np.abs(g.basis.value(pts, b) - field(pts)).max() >= eps - 1e-9


def test_sample_points_include_the_boundary_of_q():
    from agents.geometry import make_region

    tri = make_region([(0, 0), (1, 0), (0, 1)])
    pts = sample_points(tri, 10)
    assert tri.contains(pts, tol=1e-9).all()
    on_hypotenuse = np.abs(pts.sum(axis=1) - 1) < 1e-12
    assert on_hypotenuse.sum() >= 10


def test_coverage_cost_matches_brute_force():
    rng = np.random.default_rng(1)
    pts, w, robots = rng.uniform(0, 1, (500, 2)), rng.uniform(0, 1, 500), rng.uniform(0, 1, (6, 2))
    d2 = ((pts[:, None, :] - robots[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    assert coverage_cost(robots, pts, w) == pytest.approx(0.5 * float(w @ d2), rel=1e-12)


unit = st.floats(0.0, 1.0, allow_nan=False, width=64)


on_a_lattice = st.sampled_from([0.0, 0.25, 0.5, 0.75, 1.0])  # equidistant centres: ties


@given(
    points=arrays(np.float64, st.tuples(st.integers(1, 60), st.just(2)), elements=unit | on_a_lattice),
    centres=arrays(np.float64, st.tuples(st.integers(1, 32), st.just(2)), elements=unit | on_a_lattice),
)
def test_nearest_centre_is_the_first_of_the_nearest(points, centres):
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
    got = nearest_centre(points, centres)
    assert np.array_equal(got, d2.argmin(axis=1))  # argmin: the first index on a tie


@given(
    rows=arrays(np.float64, st.tuples(st.integers(1, 80), st.just(2)), elements=st.sampled_from([0.0, -0.0, 0.5, 1.0])),
    repeat=st.integers(0, 20),
)
def test_unique_rows_are_numpys_unique_rows(rows, repeat):
    """The same rows in the same order as np.unique(axis=0): repeated rows once, 0.0 and -0.0 as equal."""
    rows = np.vstack([rows, rows[:repeat]])
    assert np.array_equal(unique_rows(rows), np.unique(rows, axis=0))


def test_nearest_centre_of_many_centres_is_at_the_least_distance():
    rng = np.random.default_rng(3)
    points, centres = rng.random((500, 2)), rng.random((100, 2))
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
    got = nearest_centre(points, centres)
    assert np.allclose(d2[np.arange(500), got], d2.min(axis=1), rtol=0, atol=1e-15)


def test_weighted_kmeans_beats_random_placements_and_its_centres_are_centroids():
    rng = np.random.default_rng(2)
    g = np.linspace(0, 1, 60)
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([x.ravel(), y.ravel()])
    w = np.exp(-((pts - 0.2) ** 2).sum(axis=1) / 0.05)
    found = weighted_kmeans(pts, w, 5, restarts=5)
    centres, cost = found.centres, found.cost
    assert found.restarts == 5
    assert cost == pytest.approx(coverage_cost(centres, pts, w))
    assert all(cost <= coverage_cost(rng.uniform(0, 1, (5, 2)), pts, w) for _ in range(50))
    labels = np.argmin(((pts[:, None] - centres[None]) ** 2).sum(axis=2), axis=1)
    for k in range(5):
        mine = labels == k
        assert np.allclose(centres[k], (w[mine, None] * pts[mine]).sum(axis=0) / w[mine].sum(), atol=1e-9)


def _blobs() -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(0, 1, 40)
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([x.ravel(), y.ravel()])
    return pts, np.exp(-((pts - 0.3) ** 2).sum(axis=1) / 0.02) + 0.5 * np.exp(-((pts - 0.8) ** 2).sum(axis=1) / 0.01)


def test_a_budget_cuts_the_restarts_and_resuming_gives_what_one_call_gives():
    pts, w = _blobs()
    whole = weighted_kmeans(pts, w, 4, restarts=6)
    first = weighted_kmeans(pts, w, 4, restarts=6, budget_s=0.0)  # spent at once: one restart, then stop
    assert (whole.restarts, first.restarts) == (6, 1)
    assert first.cost == weighted_kmeans(pts, w, 4, restarts=1).cost
    rest = weighted_kmeans(pts, w, 4, restarts=6, resume=first)
    assert rest.restarts == 6 and rest.cost == whole.cost
    assert np.array_equal(rest.centres, whole.centres)


def _cache_scenario(tmp_path, budget: str):
    return small_scenario(f"truth.cache_dir='{tmp_path}'", f"truth.kmeans_budget_s={budget}", "truth.kmeans_restarts=4")


def test_a_budget_cut_result_is_cached_as_such_and_a_run_without_budget_finishes_it(tmp_path):
    pts, w = _blobs()
    n = small_scenario().robots.count
    cut = cached_kmeans(_cache_scenario(tmp_path, "1e-9"), pts, w)
    assert (cut.restarts, cut.asked) == (1, 4) and cut.seconds > 0
    again = cached_kmeans(_cache_scenario(tmp_path, "30"), pts, w)  # a budget: the cached cut is used as it is
    assert again.restarts == 1 and again.seconds == 0 and again.cost == cut.cost
    finished = cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)  # no budget: the other 3 restarts run
    assert finished.restarts == 4 and finished.resumed_from == 1 and finished.seconds > 0
    assert finished.cost == weighted_kmeans(pts, w, n, restarts=4).cost
    assert cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w).seconds == 0  # and it is cached whole


@pytest.mark.parametrize(
    "damage",
    [
        {"rng_state": np.array("not json")},
        {"rng_state": np.array("[" * 100_000)},  # nested past the interpreter's recursion limit
        {"rng_state": np.array("5")},  # JSON, but not a state
        {"rng_state": np.array('{"bit_generator": "PCG64"}')},
        {"rng_state": np.array('{"bit_generator": "PCG64", "state": {"state": -1, "inc": 1}}')},
        {"restarts": np.array(0)},
        {"restarts": np.array(np.inf)},
        {"centres": np.zeros(3)},
        {"centres": np.zeros((4, 2))},  # the right shape, but not where its cost says
        {"cost": np.array(np.nan)},
        {"cost": np.array(-1.0)},
        {"cost": np.array("cheap")},
    ],
)
def test_a_damaged_kmeans_cache_entry_is_computed_again(tmp_path, damage, caplog):
    pts, w = _blobs()
    n = small_scenario().robots.count
    cached_kmeans(_cache_scenario(tmp_path, "1e-9"), pts, w)
    (entry,) = tmp_path.glob("kmeans-*.npz")
    with np.load(entry) as data:
        arrays = {k: data[k] for k in data}
    np.savez(entry, **{**arrays, **damage})
    with caplog.at_level("INFO", logger="world.sim.truth"):
        redone = cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)
    whole = weighted_kmeans(pts, w, n, restarts=4)
    assert redone.resumed_from == 0 and redone.restarts == 4  # from scratch, not from the damaged entry
    assert redone.cost == whole.cost and np.array_equal(redone.centres, whole.centres)
    assert "weighted k-means: 4 restarts" in caplog.text


@pytest.mark.parametrize("cut", [0, 100, -1, None], ids=["empty", "truncated", "a byte short", "a .npy"])
def test_a_cache_file_that_is_not_a_whole_npz_is_computed_again(tmp_path, cut):
    pts, w = _blobs()
    cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)
    (entry,) = tmp_path.glob("kmeans-*.npz")
    if cut is None:
        with entry.open("wb") as f:
            np.save(f, np.zeros(3))
    else:
        entry.write_bytes(entry.read_bytes()[:cut])
    redone = cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)
    assert redone.seconds > 0 and redone.restarts == 4


def test_a_kmeans_cache_entry_from_before_the_budget_holds_every_restart(tmp_path):
    pts, w = _blobs()
    whole = cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)
    (entry,) = tmp_path.glob("kmeans-*.npz")
    np.savez(entry, centres=whole.centres, cost=np.array(whole.cost))  # the old format: no restart count
    old = cached_kmeans(_cache_scenario(tmp_path, "0"), pts, w)
    assert old.seconds == 0 and old.restarts == 4 and old.cost == whole.cost


def test_theorem_bound_formula():
    value = theorem_bound(
        np.array([4.0, 9.0]), np.array([1.0, 4.0]), np.array([1.0, 2.0]), 2.0, phi_eps_max=0.1, lambda0=0.5, a_max=1.0
    )
    expected = (2 * 2 * (0.1 + 0.5) + 2 * 3 * (0.2 + 0.25)) / 2.0
    assert value == pytest.approx(expected)
    assert theorem_bound(np.ones(2), np.ones(2), np.ones(2), 0.0, phi_eps_max=0.1, lambda0=1, a_max=1) == math.inf
