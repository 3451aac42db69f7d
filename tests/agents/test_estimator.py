"""The adaptation law: path integrals (eq 7), dead zone (eq 12), consensus (eq 9), projection (eqs 10-11)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import estimator_params

from agents import estimator as est
from agents.basis import make_basis
from agents.geometry import CellMoments, make_region, voronoi_cell

BASIS = make_basis((0, 1, 0, 1), 6, "auto")
M = BASIS.m


params = estimator_params


def toured_information(seed: int = 0, length: int = 60) -> est.Information:
    rng = np.random.default_rng(seed)
    pts = np.cumsum(rng.normal(0, 0.03, (length, 2)), axis=0) % 1.0
    info = est.initial_information(M, 1e-6)
    for k in range(1, length):
        seg = pts[k - 1 : k + 1]
        info = est.accumulate_path(info, BASIS, seg, np.full(2, 0.5))
    return info


def no_moments() -> CellMoments:
    return CellMoments(mass=0.0, centroid=np.zeros(2), wx=np.zeros(M), wy=np.zeros(M))


# ----------------------------------------------------------------------------- eq 7


def test_standing_still_adds_nothing_and_a_path_twice_counts_twice():
    info = est.initial_information(M, 1e-6)
    still = est.accumulate_path(info, BASIS, np.array([[0.3, 0.3], [0.3, 0.3]]), np.array([1.0, 1.0]))
    assert still is info
    seg = np.array([[0.2, 0.2], [0.3, 0.25]])
    once = est.accumulate_path(info, BASIS, seg, np.array([0.4, 0.6]))
    twice = est.accumulate_path(once, BASIS, seg[::-1], np.array([0.6, 0.4]))
    assert np.allclose(twice.Lambda - info.Lambda, 2 * (once.Lambda - info.Lambda), rtol=1e-12)
    assert np.allclose(twice.lam, 2 * once.lam, rtol=1e-12)
    assert np.allclose(twice.beta, 2 * once.beta, rtol=1e-12)


def test_a_representable_field_leaves_only_lambda0_a():
    """With phi = K^T a exactly, Lambda a - lambda = Lambda_0 a: the quadrature is consistent."""
    a = np.random.default_rng(1).uniform(0.1, 1, M)
    pts = np.column_stack([np.linspace(0, 1, 50), 0.5 + 0.3 * np.sin(np.linspace(0, 6, 50))])
    info = est.initial_information(M, 1e-6)
    for k in range(1, 50):
        seg = pts[k - 1 : k + 1]
        info = est.accumulate_path(info, BASIS, seg, BASIS.evaluate(seg) @ a)
    assert np.allclose(info.Lambda @ a - info.lam, 1e-6 * a, atol=1e-12)


def test_extreme_eigenvalues_are_exact_periodically_and_bracketed_in_between():
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(0, 0.03, (4 * est._EXACT_EVERY + 1, 2)), axis=0) % 1.0
    info = est.initial_information(M, 1e-6)
    for k in range(1, len(pts)):
        info = est.accumulate_path(info, BASIS, pts[k - 1 : k + 1], np.full(2, 0.5))
        eig = np.linalg.eigvalsh(info.Lambda)
        rounding = 1e-12 * eig[-1]  # eigenvalues are accurate to eps |Lambda|, absolutely
        if info.since_exact == 0:
            assert abs(info.lam_max - eig[-1]) <= rounding
            assert abs(info.lam_min - eig[0]) <= rounding
        # in between, Rayleigh quotients: never above the top, never below the bottom
        assert info.lam_max <= eig[-1] + rounding
        assert eig[0] - rounding <= info.lam_min
    chol = np.tril(info.chol)
    assert np.allclose(chol @ chol.T, info.Lambda, atol=1e-12)
    assert info.beta_norm == pytest.approx(float(np.linalg.norm(np.linalg.solve(chol, info.beta))), rel=1e-10)


@st.composite
def symmetric_matrices(draw) -> np.ndarray:
    """Dense, low-rank plus a ridge, diagonal (T splits into 1 x 1 blocks), block diagonal, or repeated
    eigenvalues: the cases where bisection and inverse iteration on T must each handle the blocks of T."""
    m = draw(st.integers(1, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["dense", "low rank", "diagonal", "blocks", "two clusters", "one cluster"]))
    if kind == "dense":
        x = rng.normal(size=(m, m))
        return x + x.T
    if kind == "low rank":
        x = rng.normal(size=(m, max(1, m // 4)))
        return x @ x.T + 1e-6 * np.eye(m)
    if kind == "diagonal":
        return np.diag(rng.uniform(-1, 1, m))
    if kind == "blocks":
        a = np.zeros((m, m))
        for lo in range(0, m, 3):
            x = rng.normal(size=(min(3, m - lo),) * 2)
            a[lo : lo + 3, lo : lo + 3] = x + x.T
        return a
    q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    values = np.where(np.arange(m) < m // 2, 1.0, 2.0) if kind == "two clusters" else np.ones(m)
    return (q * values) @ q.T


@given(symmetric_matrices())
def test_exact_extremes_are_the_extreme_eigenpairs(a):
    (low, high), (v_low, v_high) = est.exact_extremes(a)
    eig = np.linalg.eigvalsh(a)
    scale = max(1.0, float(np.abs(eig).max()))
    tol = 1e-12 * scale * a.shape[0]
    assert abs(low - eig[0]) <= tol and abs(high - eig[-1]) <= tol
    for value, v in ((low, v_low), (high, v_high)):
        assert abs(float(v @ v) - 1.0) <= 1e-12
        assert np.linalg.norm(a @ v - value * v) <= 1e-10 * scale


def clustered_tridiagonals():
    """Tridiagonals T = (d, e) with every eigenvalue within a few ulps of 1: d = 1 + k eps, e = k' eps with
    small integers k, k' from a seeded generator, so each T is exact in binary on every machine."""
    eps = np.finfo(float).eps
    for seed in range(2000):
        rng = np.random.default_rng(seed)
        m = int(rng.integers(2, 24))
        yield 1.0 + rng.integers(-3, 4, size=m) * eps, rng.integers(-3, 4, size=m - 1) * eps


def test_tridiagonal_eigenpair_where_bisection_gives_up_on_a_cluster():
    """Where bisection's first interval is too small for the top eigenvalue of a cluster (dstebz info 2,
    as Lambda_0 = lambda0 I under a low-rank sum can give), MRRR takes over and the pair is still exact.
    The cases are found, not assumed: rounding decides which clusters make dstebz give up."""
    given_up = []
    for d, e in clustered_tridiagonals():
        for index in (1, d.size):
            if est.lapack.dstebz(d, e, 3, 0.0, 0.0, index, index, 0.0, "B")[-1] == 2:
                given_up.append((d, e, index))
        if len(given_up) >= 5:
            break
    assert len(given_up) >= 5, "no cluster made bisection give up: the fallback is untested here"
    for d, e, index in given_up:
        t = np.diag(d) + np.diag(e, 1) + np.diag(e, -1)
        value, v = est._tridiagonal_eigenpair(d, e, index)
        exact = np.linalg.eigvalsh(t)[index - 1]
        assert abs(value - exact) < 1e-14
        assert abs(float(v @ v) - 1.0) < 1e-13 and np.linalg.norm(t @ v - value * v) < 1e-13


def test_exact_extremes_of_rounded_identities():
    """Q I Q^T rounded, whose tridiagonal form is such a cluster: both extremes are 1 and A v = v."""
    for seed in range(5):
        q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(23, 23)))
        a = q @ q.T
        (low, high), (v_low, v_high) = est.exact_extremes(a)
        assert abs(low - 1.0) < 1e-13 and abs(high - 1.0) < 1e-13
        for v in (v_low, v_high):
            assert np.allclose(a @ v, v, atol=1e-13) and abs(float(v @ v) - 1.0) < 1e-13


def test_cholesky_refuses_a_matrix_that_is_not_positive_definite():
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        est.cholesky(-np.eye(3))


# ----------------------------------------------------------------------------- eq 12


def test_dead_zone_is_exactly_zero_below_its_threshold_and_along_x_above_it():
    info = toured_information()
    p = params()
    threshold = est.dead_zone_threshold(info, p)
    rng = np.random.default_rng(2)
    for _ in range(50):
        direction = rng.normal(size=M)
        unit = direction / est.whitened_norm(info.chol, direction)  # |Lambda^-1/2 unit| = 1
        below = est.dead_zone(unit * threshold * 0.999, info, p)
        assert np.all(below == 0.0)
        x = unit * threshold * 1.5
        above = est.dead_zone(x, info, p)
        c = math.sqrt(info.lam_max) * (1.5 * threshold - threshold)
        assert np.allclose(above, x / np.linalg.norm(x) * c, rtol=1e-9)


def test_dead_zone_off_is_the_identity_in_the_law_itself():
    info = toured_information()
    a = np.full(M, 0.3)
    x = info.Lambda @ a - info.lam
    assert est.dead_zone(x, info, params(dead_zone="off")) is x
    pre, gain = est.pre_law(a, info, no_moments(), est.Neighbours.of([], M), params(dead_zone="off", zeta=0.0))
    assert gain == 1.0 and np.allclose(pre, -5.0 * x, rtol=1e-12)  # the standard law: -gamma (Lambda a - lambda)
    on, _ = est.pre_law(a, info, no_moments(), est.Neighbours.of([], M), params(zeta=0.0))
    assert np.allclose(on, -5.0 * est.dead_zone(x, info, params()), rtol=1e-12)


def test_dead_zone_term_never_opposes_the_parameter_error():
    """The proof's key step: with phi = K^T a + phi_eps and |phi_eps| <= phi_eps_max, a_tilde^T B_dz >= 0."""
    rng = np.random.default_rng(3)
    a_true = rng.uniform(0.05, 0.9, M)
    eps_max = 0.05
    pts = np.cumsum(rng.normal(0, 0.04, (80, 2)), axis=0) % 1.0
    info = est.initial_information(M, 1e-6)
    for k in range(1, 80):
        seg = pts[k - 1 : k + 1]
        phi = BASIS.evaluate(seg) @ a_true + rng.uniform(-eps_max, eps_max, 2)
        info = est.accumulate_path(info, BASIS, seg, phi)
    p = params(phi_eps_max=eps_max)
    for _ in range(200):
        a_hat = np.clip(a_true + rng.normal(0, 0.3, M), 1e-3, 1.0)
        b = est.dead_zone(info.Lambda @ a_hat - info.lam, info, p)
        assert float((a_hat - a_true) @ b) >= -1e-12


# ----------------------------------------------------------------------------- eq 9 consensus


def test_consensus_term_sums_to_zero_over_the_network():
    region = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])
    rng = np.random.default_rng(4)
    for n in (3, 8, 20):
        pts = rng.uniform(0, 1, (n, 2))
        a = rng.uniform(0, 1, (n, M))
        total = np.zeros(M)
        for i in range(n):
            cell = voronoi_cell(region, pts[i], {j: pts[j] for j in range(n) if j != i})
            pairs = [(length, a[j]) for j, length in cell.edge_lengths().items()]
            total += est.consensus_term(a[i], est.Neighbours.of(pairs, M))
        assert np.abs(total).max() < 1e-12


# ----------------------------------------------------------------------------- eqs 10-11


@given(seed=st.integers(0, 10_000), duration=st.floats(1e-3, 2.0), zeta=st.floats(0, 50), gamma=st.floats(0, 50))
def test_projection_never_leaves_the_bounds(seed, duration, zeta, gamma):
    rng = np.random.default_rng(seed)
    info = toured_information(seed % 5, length=30)
    info = est._refresh(info, info.Lambda, info.lam * rng.uniform(-50, 50), info.beta)  # hostile lambda
    p = params(gamma=gamma, zeta=zeta, max_substeps=4)
    a0 = rng.uniform(p.a_min, p.a_max, M)
    nbrs = est.Neighbours.of([(rng.uniform(0, 1), rng.uniform(-5, 5, M)) for _ in range(3)], M)
    moments = CellMoments(
        mass=rng.uniform(0.01, 1), centroid=np.zeros(2), wx=rng.normal(0, 1, M), wy=rng.normal(0, 1, M)
    )
    a, steps = est.adapt(a0, info, moments, nbrs, p, duration)
    assert 1 <= steps <= 4
    assert np.all(a >= p.a_min) and np.all(a <= p.a_max)
    # eq 11 itself never pushes a parameter that sits on a bound further out (the clip only trims overshoot)
    at_bounds = a0.copy()
    at_bounds[::3], at_bounds[1::3] = p.a_min, p.a_max
    pre, _ = est.pre_law(at_bounds, info, moments, nbrs, p)
    rate = est.projected_rate(at_bounds, pre, p)
    assert np.all(rate[::3] >= 0.0) and np.all(rate[1::3] <= 0.0)


def test_projection_mask_follows_eq_10():
    p = params()
    a = np.array([p.a_min, p.a_min, 0.5, p.a_max, p.a_max])
    pre = np.array([-1.0, 1.0, -1.0, 1.0, -1.0])
    assert est.projection_mask(a, pre, p).tolist() == [True, False, False, True, False]
    assert est.projected_rate(a, pre, p).tolist() == [0.0, 1.0, -1.0, 0.0, -1.0]


def test_adaptation_sub_steps_grow_with_the_stiffness():
    info = toured_information()
    a0 = np.full(M, 0.5)
    _, soft = est.adapt(a0, info, no_moments(), est.Neighbours.of([], M), params(gamma=0.1, zeta=0), 0.05)
    _, stiff = est.adapt(a0, info, no_moments(), est.Neighbours.of([], M), params(gamma=500, zeta=0), 0.05)
    assert soft < stiff


def test_standard_law_descends_to_the_least_squares_fit():
    """Without dead zone, consensus or F, the law is gradient descent on the path's fit error."""
    rng = np.random.default_rng(6)
    a_true = rng.uniform(0.2, 0.8, M)
    info = est.initial_information(M, 1e-6)
    for _ in range(8):  # a lawnmower over Q so every direction is excited
        for y in np.linspace(0, 1, 11):
            xs = np.linspace(0, 1, 30)
            pts = np.column_stack([xs, np.full(30, y)])
            for k in range(1, 30):
                seg = pts[k - 1 : k + 1]
                info = est.accumulate_path(info, BASIS, seg, BASIS.evaluate(seg) @ a_true)
    a = np.full(M, 0.5)
    p = params(dead_zone="off", zeta=0.0, gain=0.0, gamma=1.0)
    for _ in range(400):
        a, _ = est.adapt(a, info, no_moments(), est.Neighbours.of([], M), p, 0.5)
    assert np.abs(a - a_true).max() < 1e-3


# ----------------------------------------------------------------------------- eq 8


def triangle_rule(vertices: np.ndarray, order: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 2) and weights (k,) integrating smooth functions over a convex polygon (v, 2): a fan of
    triangles, each the image of the unit square under the collapsed (Duffy) map with Gauss-Legendre
    nodes. Independent of the grid and masks the code integrates with."""
    g, gw = np.polynomial.legendre.leggauss(order)
    u, uw = (g + 1) / 2, gw / 2
    pts, wts = [], []
    a = vertices[0]
    for b, c in zip(vertices[1:-1], vertices[2:]):
        area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        s, t = np.meshgrid(u, u, indexing="ij")
        ws, wt = np.meshgrid(uw, uw, indexing="ij")
        # (s, t) in the square -> a + s (b - a) + s t (c - b), Jacobian s |det|
        p = a[None, None, :] + s[..., None] * (b - a) + (s * t)[..., None] * (c - b)
        pts.append(p.reshape(-1, 2))
        wts.append((ws * wt * s * area2).ravel())
    return np.vstack(pts), np.concatenate(wts)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_centroid_term_is_F_a_of_eq_8_by_brute_force_integrals(seed):
    """F_i = int K (q - p)^T dq int (q - p) K^T dq / int phi_hat dq over the Voronoi cell, formed as a matrix
    from quadrature over the polygon, against the code's F a (never formed) from its grid moments."""
    from agents.geometry import estimated_moments, make_grid

    rng = np.random.default_rng(seed)
    region = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])
    pts = rng.uniform(0, 1, (6, 2))
    cell = voronoi_cell(region, pts[0], {j: pts[j] for j in range(1, 6)})
    a = rng.uniform(0.05, 1.0, M)
    q, w = triangle_rule(cell.vertices)
    assert w.sum() == pytest.approx(cell.area, rel=1e-12)
    coarse_q, coarse_w = triangle_rule(cell.vertices, order=16)  # the rule has converged: a finer one agrees
    assert float(coarse_w @ BASIS.evaluate(coarse_q)[:, 7]) == pytest.approx(
        float(w @ BASIS.evaluate(q)[:, 7]), rel=1e-9, abs=1e-12
    )
    K = BASIS.evaluate(q)  # (k, m)
    d = q - pts[0]
    W = K.T @ (d * w[:, None])  # (m, 2): int K (q - p)^T
    mass = float(w @ (K @ a))
    F = W @ W.T / mass  # eq 8
    expected = F @ a
    errors = []
    for resolution in (100, 400):
        grid = make_grid(region, BASIS, resolution)
        moments = estimated_moments(grid, grid.window(cell), a, pts[0])
        assert moments.mass == pytest.approx(mass, rel=5e-2 if resolution == 100 else 1e-2)
        errors.append(float(np.linalg.norm(est.centroid_term(a, moments) - expected) / np.linalg.norm(expected)))
    assert errors[1] < 5e-3
    assert errors[1] < errors[0]  # the grid's integrals converge to the brute-force ones
    assert float(a @ expected) >= 0.0  # F is positive semi-definite: the term a^T k F a of (19) is >= 0
