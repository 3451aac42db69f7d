"""The world's communication graph: robots whose cells share an edge of positive length."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st
from strategies import UNIT, positions

from agents.geometry import make_region
from world.sim.topology import voronoi_graph, voronoi_neighbours

PENTAGON = make_region([[0, 0], [2, 0], [2.5, 1], [1, 1.8], [-0.3, 0.9]])


@given(positions(n_min=4, n_max=25))
def test_world_graph_is_the_shared_edge_graph(pts):
    neighbours, cells = voronoi_graph(UNIT, pts)
    for i, cell in enumerate(cells):
        expected = {j for j, length in cell.edge_lengths().items() if length > 1e-9}
        assert set(neighbours[i]) == expected
        for j in neighbours[i]:
            assert i in neighbours[j]


@given(positions(n_min=4, n_max=60), st.integers(0, 2**32 - 1), st.sampled_from([UNIT, PENTAGON]))
@example(
    pts=np.array([[1.7, 0.05], [2.05, 0.4], [1.65, 0.0], [2.0, 0.35], [1.6, 0.05]]) / 2.5, seed=0, region=UNIT
)  # nearly collinear: Qhull puts a ridge's vertex at 1e13
def test_the_ridge_graph_equals_the_clipped_cell_graph(pts, seed, region):
    """The world's fast graph (Voronoi ridges clipped to Q) against the cells clipped bisector by bisector."""
    pts = pts * np.array(region.bounds[1::2]) if region is PENTAGON else pts
    pts = pts[region.contains(pts)]
    alive = np.random.default_rng(seed).uniform(size=len(pts)) > 0.2
    lattice = np.round(pts * 10) / 10  # co-circular and collinear robots
    for p in (pts, lattice):
        assert voronoi_neighbours(region, p, alive) == voronoi_graph(region, p, alive)[0]
