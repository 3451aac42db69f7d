"""Property tests for the Voronoi cells and the grid integrals (agents/geometry.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import example, given
from shapely.geometry import MultiPoint, Polygon
from strategies import UNIT, positions

from agents.basis import make_basis
from agents.geometry import (
    BOUNDARY,
    estimated_moments,
    field_moments,
    make_grid,
    make_region,
    polygon_area,
    voronoi_cell,
)

HEXAGON = make_region([(math.cos(a) + 1, math.sin(a) + 1) for a in np.linspace(0, 2 * math.pi, 7)[:-1]])


def all_cells(region, pts):
    return [voronoi_cell(region, pts[i], {j: pts[j] for j in range(len(pts)) if j != i}) for i in range(len(pts))]


@given(positions())
def test_cells_tile_the_square(pts):
    cells = all_cells(UNIT, pts)
    polys = [Polygon(c.vertices) for c in cells]
    assert sum(c.area for c in cells) == pytest.approx(1.0, abs=1e-9)
    union = shapely.union_all(polys, grid_size=1e-9)  # GEOS needs snapping for near-coincident edges
    assert union.symmetric_difference(Polygon(UNIT.vertices)).area < 1e-9
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert shapely.intersection(polys[i], polys[j], grid_size=1e-9).area < 1e-9


@given(positions())
def test_each_cell_holds_its_robot_and_the_points_nearest_it(pts):
    rng = np.random.default_rng(len(pts))
    probes = rng.uniform(0, 1, (200, 2))
    nearest = np.argmin(np.linalg.norm(probes[:, None, :] - pts[None, :, :], axis=2), axis=1)
    for i, cell in enumerate(all_cells(UNIT, pts)):
        assert cell.contains(pts[i : i + 1], tol=1e-9)[0]
        inside = cell.contains(probes, tol=-1e-9)  # strictly inside: unambiguous
        assert np.all(nearest[inside] == i)


def shapely_cells(region, pts) -> list[Polygon]:
    """The oracle: GEOS's Voronoi diagram of the points, each cell clipped to Q, in the points' order."""
    q = Polygon(region.vertices)
    return [cell.intersection(q) for cell in shapely.voronoi_polygons(MultiPoint(pts), extend_to=q, ordered=True).geoms]


@given(positions(n_min=3))
@example(np.array([(3, 1), (97, 1), (704, 250), (1, 926), (379, 0), (659, 160), (803, 0)]) / 1000.0)
@example(np.array([(85, 37), (148, 72), (243, 0), (0, 426), (257, 61), (12, 181), (150, 1)]) / 1000.0)
def test_shared_edges_are_symmetric_and_match_shapely(pts):
    """Each cell against GEOS's Voronoi cell clipped to Q; each shared edge against the two GEOS cells'
    common boundary (an intersection of polygons whose shared vertices are the same floats)."""
    cells = all_cells(UNIT, pts)
    oracle = shapely_cells(UNIT, pts)
    lengths = [c.edge_lengths() for c in cells]
    for i in range(len(pts)):
        mine = Polygon(cells[i].vertices)  # (GEOS's overlay is not robust to 1-ulp differences: compare by distance)
        assert shapely.hausdorff_distance(mine, oracle[i]) < 1e-9 and mine.area == pytest.approx(
            oracle[i].area, abs=1e-12
        )
        for j, l_ij in lengths[i].items():
            assert lengths[j].get(i, 0.0) == pytest.approx(l_ij, abs=1e-9)
            assert oracle[i].intersection(oracle[j]).length == pytest.approx(l_ij, abs=1e-9)
        boundary = sum(
            math.dist(cells[i].vertices[k], cells[i].vertices[(k + 1) % len(cells[i].vertices)])
            for k, lab in enumerate(cells[i].labels)
            if lab == BOUNDARY
        )
        assert boundary + sum(lengths[i].values()) == pytest.approx(Polygon(cells[i].vertices).length, abs=1e-9)


@given(positions(n_min=2, n_max=12))
def test_cells_in_a_hexagon_tile_it(pts):
    pts = 0.4 + 1.2 * pts  # inside the hexagon of radius 1 about (1, 1)
    cells = all_cells(HEXAGON, pts)
    assert sum(c.area for c in cells) == pytest.approx(HEXAGON.area, abs=1e-9)


def test_coincident_robots_do_not_break_the_cell():
    cell = voronoi_cell(UNIT, np.array([0.5, 0.5]), {1: np.array([0.5, 0.5]), 2: np.array([0.9, 0.5])})
    assert cell.area == pytest.approx(0.7)
    assert 1 not in cell.edge_lengths()


# ----------------------------------------------------------------------------- integrals


def test_centroids_lie_in_their_cells_and_masses_sum_to_the_integral():
    basis = make_basis(UNIT.bounds, 15, "auto")
    grid = make_grid(UNIT, basis, 200)
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (12, 2))
    a = rng.uniform(0.01, 1.0, basis.m)
    total = 0.0
    for i, cell in enumerate(all_cells(UNIT, pts)):
        m = estimated_moments(grid, grid.window(cell), a, pts[i])
        assert cell.contains(m.centroid[None, :], tol=1e-9)[0]
        total += m.mass
    whole = basis.on_grid(a, grid.gx, grid.gy).sum() * grid.cell_area
    assert total == pytest.approx(whole, rel=1e-12)  # the windows partition the grid


def test_window_of_every_cell_partitions_the_grid_points():
    basis = make_basis(UNIT.bounds, 6, "auto")
    grid = make_grid(UNIT, basis, 97)
    pts = np.random.default_rng(4).uniform(0, 1, (9, 2))
    count = np.zeros((97, 97), dtype=int)
    for cell in all_cells(UNIT, pts):
        w = grid.window(cell)
        count[w.iy, w.ix] += w.weights > 0
    # every grid point in exactly one cell, but for points on a shared edge (counted by both)
    assert np.count_nonzero(count == 0) == 0
    assert np.count_nonzero(count > 1) < 40


def _cell_integrals(resolution: int, pts: np.ndarray, a: np.ndarray):
    basis = make_basis(UNIT.bounds, 15, "auto")
    grid = make_grid(UNIT, basis, resolution)
    cells = all_cells(UNIT, pts)
    return [estimated_moments(grid, grid.window(c), a, pts[i]) for i, c in enumerate(cells)]


def test_integrals_converge_as_the_grid_is_refined():
    """Midpoint-rule cell integrals against a 1600^2 reference, averaged over 8 random networks of 10.

    Measured here (mean relative mass error, mean centroid error in units of Q's side):
    100^2: 2.2e-3, 4.5e-4; 200^2 (the default): 6.9e-4, 1.2e-4; 400^2: 2.3e-4, 4.2e-5. First order,
    because a cell's edge cuts grid cells; the robots' integrals share it, the world's truth too.
    """
    rng = np.random.default_rng(5)
    cases = [(rng.uniform(0, 1, (10, 2)), rng.uniform(0.01, 1.0, 225)) for _ in range(8)]
    references = [_cell_integrals(1600, pts, a) for pts, a in cases]
    errors = []
    for resolution in (100, 200, 400):
        mass, centroid = [], []
        for (pts, a), reference in zip(cases, references):
            got = _cell_integrals(resolution, pts, a)
            mass += [abs(g.mass - r.mass) / r.mass for g, r in zip(got, reference)]
            centroid += [float(np.linalg.norm(g.centroid - r.centroid)) for g, r in zip(got, reference)]
        errors.append((float(np.mean(mass)), float(np.mean(centroid))))
    assert errors[0][0] > errors[1][0] > errors[2][0]
    assert errors[0][1] > errors[1][1] > errors[2][1]
    assert errors[1][0] < 1e-3 and errors[1][1] < 2e-4  # the default resolution


def test_constant_density_gives_area_and_polygon_centroid():
    basis = make_basis(UNIT.bounds, 6, "auto")
    grid = make_grid(UNIT, basis, 400)
    pts = np.array([[0.2, 0.3], [0.7, 0.4], [0.5, 0.8]])
    for i, cell in enumerate(all_cells(UNIT, pts)):
        mass, centroid = field_moments(grid.window(cell), np.ones((400, 400)), pts[i])
        poly = Polygon(cell.vertices)
        assert mass == pytest.approx(poly.area, rel=5e-3)
        assert np.allclose(centroid, np.array(poly.centroid.coords[0]), atol=2e-3)


def test_polygon_area_orientation():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert polygon_area(square) == 1.0
    assert polygon_area(square[::-1]) == -1.0
