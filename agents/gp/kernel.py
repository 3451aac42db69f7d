"""A sparse Gaussian-process posterior over phi with inducing points on a tensor grid (the FITC approximation
of Snelson and Ghahramani 2006), in whitened coordinates, as pure functions over numpy arrays.

The kernel is the squared exponential k(p, q) = s^2 exp(-|p - q|^2 / (2 l^2)). It factors over x and y,
so with the inducing points Z on a tensor grid zx (Mx,) x zy (My,) the Gram matrix is K_zz = s^2 kron(Gy,
Gx) and its Cholesky factor s kron(Ly, Lx) (index j = jy Mx + jx, as the paper's basis). A point's
whitened features are phi_z(q) = (s kron(Ly, Lx))^-1 k_z(q) = s kron(Ly^-1 fy(q_y), Lx^-1 fx(q_x)): one
small matrix per axis, whatever M. A sample y at x enters only through the statistics

    A = sum phi_z(x) phi_z(x)^T / lam(x)   (M, M)        b = sum phi_z(x) (y - m0) / lam(x)   (M,)

with lam(x) = sigma_n^2 + s^2 - |phi_z(x)|^2: the sensor's noise plus what the inducing points cannot
explain of phi(x) (FITC's correction; without it, a coarse grid of inducing points fits noiseless data
by wild swings). They add up over samples and over robots, like the paper's Lambda and lambda (eq 7).
With B = I + A (well conditioned: its eigenvalues are at least 1), the posterior mean and variance are

    mu(q) = m0 + phi_z(q)^T u,  u = B^-1 b
    v(q) = s^2 - |phi_z(q)|^2 + phi_z(q)^T B^-1 phi_z(q)

A step's cost depends on M and on the points it evaluates, never on how many samples the posterior holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.estimator import cholesky
from agents.lapack import flapack as lapack

JITTER = 1e-6
"""Added to each 1-D Gram matrix's diagonal, so K_zz stays positive definite at any spacing."""


@dataclass(frozen=True, eq=False)
class Kernel:
    """The squared exponential of ``length`` and ``variance`` s^2, with inducing points zx (Mx,) x zy (My,)."""

    zx: np.ndarray
    zy: np.ndarray
    length: float
    variance: float
    lx_inv: np.ndarray  # (Mx, Mx) the inverse of the lower Cholesky factor of Gx + jitter I
    ly_inv: np.ndarray  # (My, My)

    @property
    def m(self) -> int:
        return self.zx.size * self.zy.size

    @property
    def points(self) -> np.ndarray:
        """(M, 2) the inducing points, in index order."""
        gx, gy = np.meshgrid(self.zx, self.zy)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def wx(self, xs: np.ndarray) -> np.ndarray:
        """(len(xs), Mx) the whitened factor along x, Lx^-1 fx(x) for each x."""
        return _factor(xs, self.zx, self.length) @ self.lx_inv.T

    def wy(self, ys: np.ndarray) -> np.ndarray:
        """(len(ys), My)."""
        return _factor(ys, self.zy, self.length) @ self.ly_inv.T

    def features(self, points: np.ndarray) -> np.ndarray:
        """phi_z at points (k, 2) -> (k, M)."""
        points = np.atleast_2d(points)
        wx, wy = self.wx(points[:, 0]), self.wy(points[:, 1])
        return math.sqrt(self.variance) * (wy[:, :, None] * wx[:, None, :]).reshape(len(points), self.m)

    def explained(self, points: np.ndarray) -> np.ndarray:
        """|phi_z(q)|^2 = k_z(q)^T K_zz^-1 k_z(q) at points (k, 2) -> (k,): what the inducing points explain
        of k(q, q)."""
        points = np.atleast_2d(points)
        wx, wy = self.wx(points[:, 0]), self.wy(points[:, 1])
        return self.variance * np.einsum("ij,ij->i", wx, wx) * np.einsum("ij,ij->i", wy, wy)


def make_kernel(zx: np.ndarray, zy: np.ndarray, *, length: float, variance: float) -> Kernel:
    """The kernel with inducing points zx (Mx,) x zy (My,); ``length`` > 0 and ``variance`` > 0."""
    zx, zy = np.asarray(zx, dtype=float), np.asarray(zy, dtype=float)
    lx = np.linalg.cholesky(_factor(zx, zx, length) + JITTER * np.eye(zx.size))
    ly = np.linalg.cholesky(_factor(zy, zy, length) + JITTER * np.eye(zy.size))
    return Kernel(
        zx=zx,
        zy=zy,
        length=float(length),
        variance=float(variance),
        lx_inv=np.linalg.inv(lx),
        ly_inv=np.linalg.inv(ly),
    )


def grid_kernel(bounds: tuple[float, float, float, float], *, per_side: int, length: float, variance: float) -> Kernel:
    """Inducing points at ``linspace`` over the box (xmin, xmax, ymin, ymax), boundary included."""
    xmin, xmax, ymin, ymax = bounds
    return make_kernel(
        np.linspace(xmin, xmax, per_side), np.linspace(ymin, ymax, per_side), length=length, variance=variance
    )


def _factor(u: np.ndarray, centres: np.ndarray, length: float) -> np.ndarray:
    return np.exp(-((np.asarray(u, dtype=float)[:, None] - centres[None, :]) ** 2) / (2.0 * length**2))


def inducing_per_side(length: float, width: float, *, most: int) -> int:
    """Inducing points per side at most 3/4 of ``length`` apart over ``width``, and at most ``most``: so
    spaced, they leave under 0.3% of phi's prior variance unexplained anywhere (one length scale apart, 2.8%)."""
    return max(2, min(most, math.ceil(width / (0.75 * length)) + 1))


# ----------------------------------------------------------------------------- the posterior


@dataclass(frozen=True, eq=False)
class Posterior:
    """The posterior's statistics and what is solved from them. Never changed: ``add`` makes a new one."""

    a: np.ndarray  # (M, M) sum phi_z phi_z^T / lam
    b: np.ndarray  # (M,) sum phi_z (y - m0) / lam
    chol: np.ndarray  # (M, M) lower Cholesky factor of B = I + A
    weights: np.ndarray  # (M,) u = B^-1 b: mu(q) = m0 + phi_z(q)^T u
    count: int  # samples taken in


def prior(kernel: Kernel) -> Posterior:
    """The posterior of no samples: mean m0, variance s^2 everywhere."""
    m = kernel.m
    return _solved(np.zeros((m, m)), np.zeros(m), 0)


def add(
    kernel: Kernel, post: Posterior, points: np.ndarray, values: np.ndarray, *, mean: float, noise: float
) -> Posterior:
    """The posterior with samples phi(points) = values added: points (k, 2), values (k,); ``noise`` is the
    sensor's standard deviation."""
    if len(points) == 0:
        return post
    f = kernel.features(points)
    lam = noise**2 + np.maximum(kernel.variance - np.einsum("ij,ij->i", f, f), 0.0)
    scaled = f / lam[:, None]
    residual = np.asarray(values, dtype=float) - mean
    return _solved(post.a + scaled.T @ f, post.b + scaled.T @ residual, post.count + len(points))


def _solved(a: np.ndarray, b: np.ndarray, count: int) -> Posterior:
    chol = cholesky(a + np.eye(a.shape[0]))
    weights, status = lapack.dpotrs(chol, b[:, None], lower=1)
    if status != 0:
        raise np.linalg.LinAlgError(f"the posterior's solve failed (dpotrs info {status})")
    return Posterior(a=a, b=b, chol=chol, weights=weights[:, 0], count=count)


def mean_at(kernel: Kernel, post: Posterior, points: np.ndarray, *, mean: float) -> np.ndarray:
    """mu at points (k, 2) -> (k,)."""
    return mean + kernel.features(points) @ post.weights


def mean_on_grid(kernel: Kernel, weights: np.ndarray, wx: np.ndarray, wy: np.ndarray, *, mean: float) -> np.ndarray:
    """mu on the tensor grid whose whitened factors are wx (Nx, Mx) and wy (Ny, My): (Ny, Nx)."""
    u = weights.reshape(kernel.zy.size, kernel.zx.size)
    return mean + math.sqrt(kernel.variance) * (wy @ u @ wx.T)


def variance_at(kernel: Kernel, post: Posterior, points: np.ndarray) -> np.ndarray:
    """v at points (k, 2) -> (k,), at least 0."""
    points = np.atleast_2d(points)
    if len(points) == 0:
        return np.zeros(0)
    f = kernel.features(points)
    solved, status = lapack.dtrtrs(post.chol, f.T, lower=1)  # (M, k): L_B^-1 phi_z
    if status != 0:
        raise np.linalg.LinAlgError(f"the variance's solve failed (dtrtrs info {status})")
    v = kernel.variance - np.einsum("ij,ij->i", f, f) + np.einsum("ij,ij->j", solved, solved)
    return np.maximum(v, 0.0)


def variance_on_grid(kernel: Kernel, post: Posterior, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """v on the tensor grid xs (Nx,) x ys (Ny,): (Ny, Nx)."""
    gx, gy = np.meshgrid(xs, ys)
    return variance_at(kernel, post, np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
