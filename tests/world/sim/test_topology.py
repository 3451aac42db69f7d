"""The world's communication graph: robots whose cells share an edge of positive length."""

from __future__ import annotations

from hypothesis import given
from test_geometry import UNIT, positions

from world.sim.topology import voronoi_graph


@given(positions(n_min=4, n_max=25))
def test_world_graph_is_the_shared_edge_graph(pts):
    neighbours, cells = voronoi_graph(UNIT, pts)
    for i, cell in enumerate(cells):
        expected = {j for j, length in cell.edge_lengths().items() if length > 1e-9}
        assert set(neighbours[i]) == expected
        for j in neighbours[i]:
            assert i in neighbours[j]
