"""The Gaussian basis of eq 4, K_j(q) = exp(-|q - mu_j|^2 / (2 sigma^2)) / (2 pi sigma).

Centres sit on a regular grid over the bounding box of Q, boundary included. Because a Gaussian
factors over x and y, the basis evaluated on a tensor grid of points is ``scale * Gy[iy, jy] *
Gx[ix, jx]``; integrals over a masked grid are then two small matrix products, and no (points x m)
matrix is ever stored.

Ordering: basis index ``j = jy * nx + jx`` (row-major, rows along y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class GaussianBasis:
    """m = nx * ny Gaussians of width ``sigma`` centred at ``cx[jx], cy[jy]``."""

    cx: np.ndarray  # (nx,)
    cy: np.ndarray  # (ny,)
    sigma: float

    @property
    def nx(self) -> int:
        return self.cx.size

    @property
    def ny(self) -> int:
        return self.cy.size

    @property
    def m(self) -> int:
        return self.nx * self.ny

    @property
    def scale(self) -> float:
        """The paper's normalisation 1 / (2 pi sigma) (sic: sigma, not sigma^2)."""
        return 1.0 / (2.0 * math.pi * self.sigma)

    @property
    def centres(self) -> np.ndarray:
        """(m, 2) centres in basis order."""
        gx, gy = np.meshgrid(self.cx, self.cy)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def factor_x(self, xs: np.ndarray) -> np.ndarray:
        """(len(xs), nx) unnormalised 1-D Gaussians along x."""
        return _gaussian(xs, self.cx, self.sigma)

    def factor_y(self, ys: np.ndarray) -> np.ndarray:
        """(len(ys), ny) unnormalised 1-D Gaussians along y."""
        return _gaussian(ys, self.cy, self.sigma)

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """K at arbitrary points: (k, 2) -> (k, m)."""
        points = np.atleast_2d(points)
        fx = self.factor_x(points[:, 0])  # (k, nx)
        fy = self.factor_y(points[:, 1])  # (k, ny)
        return self.scale * (fy[:, :, None] * fx[:, None, :]).reshape(len(points), self.m)

    def value(self, points: np.ndarray, a: np.ndarray, *, chunk: int = 8192) -> np.ndarray:
        """phi_hat = K^T a at arbitrary points (k, 2) -> (k,), in chunks to bound memory."""
        points = np.atleast_2d(points)
        out = np.empty(len(points))
        for start in range(0, len(points), chunk):
            out[start : start + chunk] = self.evaluate(points[start : start + chunk]) @ a
        return out

    def on_grid(self, a: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """phi_hat = K^T a on the tensor grid whose factors are ``gx`` (Nx, nx), ``gy`` (Ny, ny): (Ny, Nx)."""
        return self.scale * (gy @ (a.reshape(self.ny, self.nx) @ gx.T))

    def project_grid(self, weights: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """sum over grid points of K(q) w(q): weights (Ny, Nx) -> (m,)."""
        return self.scale * (gy.T @ weights @ gx).ravel()


FACTOR_CUTOFF = 1e-30
"""1-D factors below this are set to zero (beyond about 11.7 sigma). Without it, products of far-off
Gaussians underflow to subnormal floats, which make the Cholesky factorisation of Lambda 4x slower."""


def _gaussian(u: np.ndarray, centres: np.ndarray, sigma: float) -> np.ndarray:
    f = np.exp(-((u[:, None] - centres[None, :]) ** 2) / (2.0 * sigma**2))
    f[f < FACTOR_CUTOFF] = 0.0
    return f


def make_basis(bounds: tuple[float, float, float, float], per_side: int, sigma: float | str) -> GaussianBasis:
    """Centres at ``linspace`` over (xmin, xmax, ymin, ymax); ``sigma='auto'`` is half the spacing."""
    xmin, xmax, ymin, ymax = bounds
    if per_side == 1:
        cx, cy = np.array([(xmin + xmax) / 2]), np.array([(ymin + ymax) / 2])
        spacing = min(xmax - xmin, ymax - ymin)
    else:
        cx, cy = np.linspace(xmin, xmax, per_side), np.linspace(ymin, ymax, per_side)
        spacing = min(cx[1] - cx[0], cy[1] - cy[0])
    width = spacing / 2.0 if sigma == "auto" else float(sigma)
    return GaussianBasis(cx=cx, cy=cy, sigma=width)
