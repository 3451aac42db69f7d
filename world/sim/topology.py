"""The communication graph: robots whose Voronoi cells in Q share an edge of positive length.

The world stands in for the radio's discovery: it computes this graph from the true positions and
tells each robot its neighbours' ids.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import Delaunay, QhullError, Voronoi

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


def voronoi_cells(region: Region, positions: np.ndarray, alive: np.ndarray | None = None) -> list[Cell]:
    """Each robot's true cell, by clipping Q with the bisectors of its Delaunay neighbours; robots not
    ``alive`` get the cell they would have alone."""
    return voronoi_graph(region, positions, alive)[1]


def voronoi_graph(
    region: Region, positions: np.ndarray, alive: np.ndarray | None = None
) -> tuple[list[tuple[int, ...]], list[Cell]]:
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


def voronoi_neighbours(region: Region, positions: np.ndarray, alive: np.ndarray | None = None) -> list[tuple[int, ...]]:
    """The graph of ``voronoi_graph`` without building the cells: each Voronoi ridge of the live robots,
    clipped to Q, is an edge if it keeps more than MIN_SHARED_EDGE of its length (one Qhull call and a
    segment clip per ridge; the cells are the same bisectors, so the graph is the same)."""
    n = len(positions)
    alive = np.ones(n, dtype=bool) if alive is None else alive
    ids = np.flatnonzero(alive)
    pts = positions[ids]
    if len(ids) < 4 or len(np.unique(pts, axis=0)) < len(ids):
        return voronoi_graph(region, positions, alive)[0]
    try:
        vor = Voronoi(pts)
    except QhullError:  # degenerate (collinear) positions: the clipping is exact for those
        return voronoi_graph(region, positions, alive)[0]
    keep = _ridge_lengths_inside(region, vor, pts) > MIN_SHARED_EDGE
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for a, b in vor.ridge_points[keep]:
        i, j = int(ids[a]), int(ids[b])
        neighbours[i].add(j)
        neighbours[j].add(i)
    return [tuple(sorted(s)) for s in neighbours]


def _ridge_lengths_inside(region: Region, vor: Voronoi, pts: np.ndarray) -> np.ndarray:
    """(R,) length inside Q of each Voronoi ridge. A ridge is an interval [t0, t1] of the bisector
    line m + t u (m: the two robots' midpoint, inside Q; u: unit) and is clipped there, so vertices far
    away (nearly collinear robots put some at 1e13) or at infinity cost no precision."""
    a, b = vor.ridge_points[:, 0], vor.ridge_points[:, 1]
    m = (pts[a] + pts[b]) / 2
    tangent = pts[b] - pts[a]
    u = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.hypot(tangent[:, 0], tangent[:, 1])[:, None]
    ridges = np.array(vor.ridge_vertices)  # (R, 2); -1: at infinity
    unbounded = (ridges < 0).any(axis=1)
    t = np.einsum("rkj,rj->rk", vor.vertices[np.maximum(ridges, 0)] - m[:, None, :], u)  # (R, 2)
    t0, t1 = t.min(axis=1), t.max(axis=1)
    # an unbounded ridge runs from its vertex away from the other robots
    finite_t = np.where(ridges[:, 0] >= 0, t[:, 0], t[:, 1])
    away = np.einsum("rj,rj->r", m - pts.mean(axis=0), u) >= 0
    t0 = np.where(unbounded, np.where(away, finite_t, -np.inf), t0)
    t1 = np.where(unbounded, np.where(away, np.inf, finite_t), t1)
    # Q: normals @ (m + t u) <= offsets, for every edge
    slack = region.offsets[None, :] - m @ region.normals.T  # (R, K), >= 0: m is in Q
    rate = u @ region.normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = slack / rate
    hi = np.minimum(t1, np.min(np.where(rate > 0, limit, np.inf), axis=1))
    lo = np.maximum(t0, np.max(np.where(rate < 0, limit, -np.inf), axis=1))
    return np.clip(hi - lo, 0.0, None)
