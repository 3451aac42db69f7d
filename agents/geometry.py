"""Voronoi cells clipped to a convex environment, and integrals over them on a grid.

A cell is Q cut by the bisector half-planes of the robot and each neighbour it knows of. Every edge
remembers which half-plane made it, so the shared edge length l_ij (the consensus weight of eq 9)
falls out of the clipping. Integrals use the midpoint rule on a regular grid over Q's bounding box,
restricted to the cell's bounding window, so one cell costs a few thousand grid points.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from agents.basis import GaussianBasis, make_basis

if TYPE_CHECKING:
    from protocol.scenario import Scenario

BOUNDARY = -1
"""Edge label of an edge that lies on the boundary of Q."""

_INSIDE_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Region:
    """A convex polygon Q with counter-clockwise vertices (k, 2); inside means ``normals @ q <= offsets``."""

    vertices: np.ndarray
    normals: np.ndarray  # (k, 2) outward unit normals
    offsets: np.ndarray  # (k,)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        (xmin, ymin), (xmax, ymax) = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return float(xmin), float(xmax), float(ymin), float(ymax)

    @property
    def area(self) -> float:
        return polygon_area(self.vertices)

    def contains(self, points: np.ndarray, *, tol: float = 1e-9) -> np.ndarray:
        """(k, 2) -> (k,) bool."""
        return np.all(np.atleast_2d(points) @ self.normals.T <= self.offsets + tol, axis=1)

    def clamp(self, point: np.ndarray) -> np.ndarray:
        """The nearest point of Q to ``point`` (2,)."""
        if self.contains(point[None, :], tol=0.0)[0]:
            return point
        best, best_d = point, math.inf
        v = self.vertices
        for k in range(len(v)):
            a, b = v[k], v[(k + 1) % len(v)]
            ab = b - a
            t = min(1.0, max(0.0, float(np.dot(point - a, ab) / np.dot(ab, ab))))
            q = a + t * ab
            d = float(np.hypot(*(point - q)))
            if d < best_d:
                best, best_d = q, d
        return np.array(best, dtype=float)


def make_region(vertices: np.ndarray | list) -> Region:
    v = np.asarray(vertices, dtype=float)
    edges = np.roll(v, -1, axis=0) - v
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", normals, v)
    return Region(vertices=v, normals=normals, offsets=offsets)


def polygon_area(vertices: np.ndarray) -> float:
    if len(vertices) < 3:
        return 0.0
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@dataclass(frozen=True, eq=False)
class Cell:
    """A convex polygon (v, 2), counter-clockwise; ``labels[k]`` names the edge from vertex k to k+1."""

    vertices: np.ndarray
    labels: tuple[int, ...]

    @property
    def area(self) -> float:
        return polygon_area(self.vertices)

    @property
    def is_empty(self) -> bool:
        return len(self.vertices) < 3

    def edge_lengths(self) -> dict[int, float]:
        """Shared edge length l_ij per neighbour label (boundary edges left out)."""
        out: dict[int, float] = {}
        v = self.vertices
        for k, label in enumerate(self.labels):
            if label == BOUNDARY:
                continue
            a, b = v[k], v[(k + 1) % len(v)]
            out[label] = out.get(label, 0.0) + math.hypot(b[0] - a[0], b[1] - a[1])
        return out

    def halfplanes(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward normals (v, 2) and offsets (v,) of the cell's edges."""
        v = self.vertices
        edges = np.roll(v, -1, axis=0) - v
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        return normals, np.einsum("ij,ij->i", normals, v)

    def contains(self, points: np.ndarray, *, tol: float = _INSIDE_TOL) -> np.ndarray:
        """(k, 2) -> (k,) bool, boundary included."""
        if self.is_empty:
            return np.zeros(len(points), dtype=bool)
        normals, offsets = self.halfplanes()
        scale = np.linalg.norm(normals, axis=1)
        return np.all(points @ normals.T - offsets <= tol * scale, axis=1)


def _clip(
    vertices: list[tuple[float, float]], labels: list[int], nx: float, ny: float, b: float, label: int
) -> tuple[list[tuple[float, float]], list[int]]:
    """Keep the part of a convex polygon with nx*x + ny*y <= b; the new edge gets ``label``."""
    out_v: list[tuple[float, float]] = []
    out_l: list[int] = []
    count = len(vertices)
    sides = [nx * x + ny * y - b for x, y in vertices]
    for k in range(count):
        x0, y0 = vertices[k]
        x1, y1 = vertices[(k + 1) % count]
        s0, s1 = sides[k], sides[(k + 1) % count]
        if s0 <= 0.0:
            out_v.append((x0, y0))
            out_l.append(labels[k])
            if s1 > 0.0:
                t = s0 / (s0 - s1)
                out_v.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
                out_l.append(label)
        elif s1 <= 0.0:
            t = s0 / (s0 - s1)
            out_v.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
            out_l.append(labels[k])
    # drop zero-length edges (a vertex exactly on the cutting line makes one)
    keep_v, keep_l = [], []
    for k in range(len(out_v)):
        x0, y0 = out_v[k]
        x1, y1 = out_v[(k + 1) % len(out_v)]
        if abs(x1 - x0) + abs(y1 - y0) > 1e-15:
            keep_v.append(out_v[k])
            keep_l.append(out_l[k])
    return keep_v, keep_l


def voronoi_cell(region: Region, own: np.ndarray, others: Mapping[int, np.ndarray]) -> Cell:
    """Robot's Voronoi cell in Q from its own position (2,) and the positions of the robots it knows."""
    vertices = [(float(x), float(y)) for x, y in region.vertices]
    labels = [BOUNDARY] * len(vertices)
    px, py = float(own[0]), float(own[1])
    for j in sorted(others):
        qx, qy = float(others[j][0]), float(others[j][1])
        nx, ny = qx - px, qy - py
        if nx == 0.0 and ny == 0.0:
            continue  # coincident robots have no bisector; the caller sees no shared edge
        b = nx * (px + qx) / 2.0 + ny * (py + qy) / 2.0
        vertices, labels = _clip(vertices, labels, nx, ny, b, j)
        if len(vertices) < 3:
            break
    if len(vertices) < 3:
        return Cell(vertices=np.zeros((0, 2)), labels=())
    return Cell(vertices=np.array(vertices), labels=tuple(labels))


@dataclass(frozen=True, eq=False)
class CellWindow:
    """The grid points of one cell: the bounding window's index ranges and midpoint weights (by, bx)."""

    iy: slice
    ix: slice
    weights: np.ndarray  # dA where the grid point is in the cell, else 0
    x: np.ndarray  # (bx,)
    y: np.ndarray  # (by,)


@dataclass(frozen=True, eq=False)
class IntegrationGrid:
    """Midpoints of an N x N grid over Q's bounding box, with Q's mask and the basis factors on it."""

    xs: np.ndarray  # (Nx,)
    ys: np.ndarray  # (Ny,)
    dx: float
    dy: float
    inside: np.ndarray  # (Ny, Nx) bool: grid point in Q
    fills_box: bool  # every grid point is in Q (Q is its bounding box)
    gx: np.ndarray  # (Nx, nx) basis factor along x
    gy: np.ndarray  # (Ny, ny)
    basis: GaussianBasis

    @property
    def cell_area(self) -> float:
        return self.dx * self.dy

    @property
    def points(self) -> np.ndarray:
        """(Ny * Nx, 2) all grid points, row-major over y."""
        gx, gy = np.meshgrid(self.xs, self.ys)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def window(self, cell: Cell) -> CellWindow:
        x0 = self.xs[0] - self.dx / 2
        y0 = self.ys[0] - self.dy / 2
        if cell.is_empty:
            return CellWindow(slice(0, 0), slice(0, 0), np.zeros((0, 0)), self.xs[:0], self.ys[:0])
        (vx0, vy0), (vx1, vy1) = cell.vertices.min(axis=0), cell.vertices.max(axis=0)
        ix0 = max(0, math.ceil((vx0 - x0) / self.dx - 0.5 - 1e-9))
        ix1 = min(self.xs.size - 1, math.floor((vx1 - x0) / self.dx - 0.5 + 1e-9))
        iy0 = max(0, math.ceil((vy0 - y0) / self.dy - 0.5 - 1e-9))
        iy1 = min(self.ys.size - 1, math.floor((vy1 - y0) / self.dy - 0.5 + 1e-9))
        ix, iy = slice(ix0, max(ix0, ix1 + 1)), slice(iy0, max(iy0, iy1 + 1))
        x, y = self.xs[ix], self.ys[iy]
        inside = _row_intervals(cell, x, y)
        if not self.fills_box:
            inside &= self.inside[iy, ix]
        return CellWindow(iy=iy, ix=ix, weights=inside * self.cell_area, x=x, y=y)


def _row_intervals(cell: Cell, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(len(y), len(x)) mask of grid points in the convex cell, from each row's x-interval.

    Edge k says nx x + ny y <= b: an upper bound on x where nx > 0, a lower bound where nx < 0,
    and a condition on the row alone where nx = 0.
    """
    v = cell.vertices
    w = np.empty_like(v)
    w[:-1], w[-1] = v[1:], v[0]
    nx, ny = w[:, 1] - v[:, 1], v[:, 0] - w[:, 0]  # outward normals of a counter-clockwise polygon
    limit = (nx * v[:, 0] + ny * v[:, 1])[:, None] - ny[:, None] * y[None, :]  # (E, by)
    tol = 1e-12
    pos, neg, flat = nx > 0, nx < 0, nx == 0
    upper = (limit[pos] / nx[pos, None]).min(axis=0) + tol if pos.any() else np.full(y.size, np.inf)
    lower = (limit[neg] / nx[neg, None]).max(axis=0) - tol if neg.any() else np.full(y.size, -np.inf)
    mask = (x[None, :] >= lower[:, None]) & (x[None, :] <= upper[:, None])
    if flat.any():
        mask &= np.all(limit[flat] >= -tol, axis=0)[:, None]
    return mask


def make_grid(region: Region, basis: GaussianBasis, resolution: int) -> IntegrationGrid:
    xmin, xmax, ymin, ymax = region.bounds
    dx, dy = (xmax - xmin) / resolution, (ymax - ymin) / resolution
    xs = xmin + dx * (np.arange(resolution) + 0.5)
    ys = ymin + dy * (np.arange(resolution) + 0.5)
    gxx, gyy = np.meshgrid(xs, ys)
    inside = region.contains(np.column_stack([gxx.ravel(), gyy.ravel()]), tol=1e-12).reshape(gxx.shape)
    return IntegrationGrid(
        xs=xs,
        ys=ys,
        dx=dx,
        dy=dy,
        inside=inside,
        fills_box=bool(inside.all()),
        gx=basis.factor_x(xs),
        gy=basis.factor_y(ys),
        basis=basis,
    )


@dataclass(frozen=True, eq=False)
class Geometry:
    """What every robot of a scenario shares: Q, the basis and the integration grid."""

    region: Region
    basis: GaussianBasis
    grid: IntegrationGrid


def make_geometry(scenario: Scenario) -> Geometry:
    region = make_region(scenario.region.vertices)
    basis = make_basis(region.bounds, scenario.basis.per_side, scenario.basis.sigma)
    return Geometry(region=region, basis=basis, grid=make_grid(region, basis, scenario.integration.resolution))


@dataclass(frozen=True)
class CellMoments:
    """Mass, centroid and the first moments of the basis about p over one cell (eq 8's factors)."""

    mass: float
    centroid: np.ndarray  # (2,)
    wx: np.ndarray  # (m,) integral of K(q) (q_x - p_x)
    wy: np.ndarray  # (m,) integral of K(q) (q_y - p_y)


def estimated_moments(
    grid: IntegrationGrid, window: CellWindow, a_hat: np.ndarray, position: np.ndarray
) -> CellMoments:
    """M_hat, C_hat under phi_hat = K^T a_hat, and the factors of F (eq 8), over the window."""
    gx, gy = grid.gx[window.ix], grid.gy[window.iy]
    phi = grid.basis.on_grid(a_hat, gx, gy)
    mass, centroid = _mass_centroid(window, phi, position)
    dxw = window.weights * (window.x[None, :] - position[0])
    dyw = window.weights * (window.y[:, None] - position[1])
    wx = grid.basis.project_grid(dxw, gx, gy)
    wy = grid.basis.project_grid(dyw, gx, gy)
    return CellMoments(mass=mass, centroid=centroid, wx=wx, wy=wy)


def field_moments(window: CellWindow, phi_grid: np.ndarray, position: np.ndarray) -> tuple[float, np.ndarray]:
    """Mass and centroid under a density given on the whole grid (Ny, Nx)."""
    return _mass_centroid(window, phi_grid[window.iy, window.ix], position)


def _mass_centroid(window: CellWindow, phi: np.ndarray, position: np.ndarray) -> tuple[float, np.ndarray]:
    w = window.weights * phi
    mass = float(w.sum())
    if mass <= 0.0:
        return 0.0, np.array(position, dtype=float)
    cx = float(w.sum(axis=0) @ window.x) / mass
    cy = float(w.sum(axis=1) @ window.y) / mass
    return mass, np.array([cx, cy])
