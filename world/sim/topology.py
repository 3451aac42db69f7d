"""The communication graph: robots whose Voronoi cells in Q share an edge of positive length.

The world stands in for the radio's discovery: it computes this graph from the true positions and
tells each robot its neighbours' ids.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import Delaunay, QhullError

from agents.geometry import Cell, Region, voronoi_cell

MIN_SHARED_EDGE = 1e-9


def delaunay_candidates(positions: np.ndarray) -> list[set[int]]:
    """A superset of each robot's Voronoi neighbours: its Delaunay neighbours (all pairs if degenerate)."""
    n = len(positions)
    out: list[set[int]] = [set() for _ in range(n)]
    pairs = None
    if n >= 4:
        try:
            tri = Delaunay(positions)
            pairs = {(int(a), int(b)) for simplex in tri.simplices for a, b in itertools.combinations(simplex, 2)}
            if len({int(v) for simplex in tri.simplices for v in simplex}) < n:
                pairs = None  # coincident points were merged: fall back to every pair
        except QhullError:
            pairs = None
    if pairs is None:
        pairs = set(itertools.combinations(range(n), 2))
    for a, b in pairs:
        out[a].add(b)
        out[b].add(a)
    return out


def voronoi_graph(region: Region, positions: np.ndarray,
                  alive: np.ndarray | None = None) -> tuple[list[tuple[int, ...]], list[Cell]]:
    """Neighbour ids per robot (sorted) and the true cells. Robots not ``alive`` are left out."""
    n = len(positions)
    alive = np.ones(n, dtype=bool) if alive is None else alive
    ids = np.flatnonzero(alive)
    candidates = delaunay_candidates(positions[ids])
    neighbours: list[set[int]] = [set() for _ in range(n)]
    cells: list[Cell] = [voronoi_cell(region, positions[i], {}) for i in range(n)]
    for local, i in enumerate(ids):
        others = {int(ids[j]): positions[ids[j]] for j in candidates[local]}
        cell = voronoi_cell(region, positions[i], others)
        cells[i] = cell
        for j, length in cell.edge_lengths().items():
            if length > MIN_SHARED_EDGE:
                neighbours[i].add(j)
                neighbours[j].add(int(i))
    return [tuple(sorted(s)) for s in neighbours], cells
