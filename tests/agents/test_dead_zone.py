"""The dead zone's variants against their derivation (docs/dead-zone.md), adversarially.

Eq 12 is checked against an implementation written here from the paper's formula (eigendecompositions,
spectral norms), never against the code's own threshold; worst-case phi_eps sign patterns are built by a
sign iteration; the safe threshold must keep a_tilde^T B_dz >= 0 against all of them, and the verbatim one is
shown failing where the two broken steps of the paper's argument predict.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import estimator_params

from agents import estimator as est
from agents.basis import make_basis
from agents.geometry import CellMoments
from agents.tour import plan_tour

BASIS = make_basis((0, 1, 0, 1), 6, "auto")
M = BASIS.m
# Gaussians a third as wide as their spacing represent a constant badly: sign patterns then beat it
NARROW = make_basis((0, 1, 0, 1), 6, 0.03)


params = estimator_params


def tour_path(seed: int, centres: int = 8, step: float = 0.01) -> np.ndarray:
    """A robot's path (k, 2): a tour through a few basis centres, sampled every ``step``."""
    rng = np.random.default_rng(seed)
    chosen = BASIS.centres[rng.choice(M, centres, replace=False)]
    start = rng.uniform(0, 1, 2)
    waypoints = np.vstack([start, chosen[plan_tour(start, chosen)]])
    pts = [waypoints[0]]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        count = max(1, math.ceil(np.linalg.norm(b - a) / step))
        pts += [a + (b - a) * t for t in np.arange(1, count + 1) / count]
    return np.array(pts)


def exact(info: est.Information) -> est.Information:
    """The same information with its extreme eigenvalues solved exactly (as every few steps in a run)."""
    forced = replace(info, since_exact=est._EXACT_EVERY)
    return est._refresh(forced, info.Lambda, info.lam, info.beta)


def information(points: np.ndarray, values: np.ndarray, lambda0: float = 1e-6, basis=BASIS) -> est.Information:
    """Eq 7 along the polyline through ``points`` with readings ``values``, in one step."""
    return exact(est.accumulate_path(est.initial_information(basis.m, lambda0), basis, points, values))


def segment_path(seed: int, k: int = 14) -> np.ndarray:
    """k samples (k, 2) along a straight segment between two random points of [0.1, 0.9]^2."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.1, 0.9, 2), rng.uniform(0.1, 0.9, 2)
    return a + (b - a) * np.linspace(0, 1, k)[:, None]


def best_sign_pattern(A: np.ndarray, Lambda: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The signs s (k,) maximising |Lambda^-1/2 A (sqrt(w) s)| over all 2^k patterns (k small): the worst
    phi_eps = phi_eps_max s, since a convex function on the box |phi_eps| <= phi_eps_max peaks at a vertex."""
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=len(w))))
    F = signs * np.sqrt(w)
    G = A.T @ np.linalg.solve(Lambda, A)
    return signs[int(np.argmax(np.einsum("ij,jk,ik->i", F, G, F)))]


def root_and_inverse_root(Lambda: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, V = np.linalg.eigh(Lambda)
    return (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T


def worst_sign_pattern(A: np.ndarray, Lambda: np.ndarray, *, iterations: int = 50) -> np.ndarray:
    """Signs s (k,) that make |Lambda^-1/2 A (s * scale)| large: s <- sign(G s) with G = A^T Lambda^-1 A never
    decreases s^T G s (G is positive semi-definite), starting from G's top eigenvector."""
    G = A.T @ np.linalg.solve(Lambda, A)
    _, vectors = np.linalg.eigh(G)
    s = np.sign(vectors[:, -1])
    s[s == 0] = 1.0
    for _ in range(iterations):
        new = np.sign(G @ s)
        new[new == 0] = 1.0
        if np.array_equal(new, s):
            break
        s = new
    return s


# ----------------------------------------------------------------------------- eq 12 from the paper


def paper_dead_zone(
    x: np.ndarray, Lambda: np.ndarray, beta: np.ndarray, *, phi_eps_max: float, lambda0: float, a_max: float
) -> np.ndarray:
    """Eq 12 as printed: B_dz(x) = 0 if C(x) < 0, else x / |x| C(x), with
    C(x) = |Lambda^1/2| (|Lambda^-1/2 x| - |Lambda^-1/2 beta| phi_eps_max - |Lambda^-1/2 Lambda_0| a_max)."""
    root, inv_root = root_and_inverse_root(Lambda)
    Lambda0 = lambda0 * np.eye(len(x))
    c = np.linalg.norm(root, 2) * (
        np.linalg.norm(inv_root @ x)
        - np.linalg.norm(inv_root @ beta) * phi_eps_max
        - np.linalg.norm(inv_root @ Lambda0, 2) * a_max
    )
    return np.zeros_like(x) if c < 0 else x / np.linalg.norm(x) * c


def test_eq_12_matches_the_papers_formula_far_from_and_near_its_threshold():
    rng = np.random.default_rng(0)
    pts = tour_path(0)
    info = information(pts, rng.uniform(0.05, 1, len(pts)))
    p = params()
    root, inv_root = root_and_inverse_root(info.Lambda)
    threshold = np.linalg.norm(inv_root @ info.beta) * p.phi_eps_max + np.linalg.norm(inv_root * p.lambda0, 2) * p.a_max
    rounding = 1e-9 * np.linalg.norm(root, 2) * threshold  # C is a difference of terms of this size
    for scale in (0.2, 0.9, 1 - 1e-6, 1 + 1e-6, 1.01, 1.5, 30.0):
        for _ in range(10):
            d = rng.normal(size=M)
            x = d / np.linalg.norm(inv_root @ d) * threshold * scale
            ours = est.dead_zone(x, info, p)
            expected = paper_dead_zone(
                x, info.Lambda, info.beta, phi_eps_max=p.phi_eps_max, lambda0=p.lambda0, a_max=p.a_max
            )
            if scale < 1:
                assert np.all(ours == 0.0) and np.all(expected == 0.0)
            else:
                assert np.linalg.norm(ours) > 0.0
                assert np.linalg.norm(ours - expected) <= rounding + 1e-9 * np.linalg.norm(expected)
                assert np.allclose(ours / np.linalg.norm(ours), x / np.linalg.norm(x), rtol=1e-12)


def test_the_dead_zone_is_continuous_at_its_threshold():
    """C(x) -> 0 as |Lambda^-1/2 x| falls to the threshold: no jump in the adaptation law."""
    rng = np.random.default_rng(1)
    pts = tour_path(1)
    info = information(pts, rng.uniform(0.05, 1, len(pts)))
    for mode in ("verbatim", "safe", "l2"):
        p = params(dead_zone=mode)
        threshold = est.THRESHOLDS[mode](info, p)
        d = rng.normal(size=M)
        unit = d / est.whitened_norm(info.chol, d)
        sizes = [np.linalg.norm(est.dead_zone(unit * threshold * (1 + e), info, p)) for e in (1e-2, 1e-4, 1e-6)]
        assert sizes[0] > sizes[1] > sizes[2] > 0.0
        assert sizes[2] < 1e-3 * sizes[0]


# ----------------------------------------------------------------------------- the safe threshold


def mismatch(points: np.ndarray, a: np.ndarray, eps: np.ndarray, lambda0: float = 1e-6, basis=BASIS):
    """phi = K^T a - phi_eps at the samples, its information, and lambda_eps = Lambda a - lambda."""
    values = basis.evaluate(points) @ a - eps
    info = information(points, values, lambda0, basis)
    return info, info.Lambda @ a - info.lam


def test_lemma_2_the_whitened_path_mismatch_is_at_most_its_path_energy():
    for seed in range(6):
        rng = np.random.default_rng(seed)
        pts = tour_path(seed)
        w = est.trapezoid_weights(pts)
        A = BASIS.evaluate(pts).T * np.sqrt(w)
        info = information(pts, np.ones(len(pts)))
        s = worst_sign_pattern(A, info.Lambda)
        for f in (s, rng.uniform(-1, 1, len(pts)), np.ones(len(pts))):
            v = A @ (np.sqrt(w) * f)
            assert est.whitened_norm(info.chol, v) ** 2 <= float(w @ f**2) * (1 + 1e-9)
        assert info.beta_norm <= math.sqrt(info.length) * (1 + 1e-12)
        # with the prior: |Lambda^-1/2 (v + Lambda_0 a)|^2 <= sum w phi_eps^2 + a^T Lambda_0 a, for a in the box
        a = rng.uniform(1e-3, 1.0, M)
        eps = 0.05 * s
        full, lam_eps = mismatch(pts, a, eps)
        bound = float(w @ eps**2) + 1e-6 * float(a @ a)
        assert est.whitened_norm(full.chol, lam_eps) ** 2 <= bound * (1 + 1e-9)
        assert info.length == pytest.approx(float(np.sum(np.hypot(*np.diff(pts, axis=0).T))), rel=1e-12)


@pytest.mark.parametrize("seed", [4, 7])
def test_worst_case_sign_patterns_break_the_verbatim_step_and_not_the_safe_threshold(seed):
    """Gap 2: |Lambda^-1/2 int K phi_eps| <= |Lambda^-1/2 beta| phi_eps_max fails for a phi_eps that changes
    sign along the path. The worst pattern is found by exhaustion; with Lambda_0 tiny the prior term is
    negligible and the pattern alone decides. (With the default sigma, half the spacing, a constant is so
    nearly in the span of the basis that the constant pattern is within 1e-4 of the worst.)"""
    lambda0, eps_max = 1e-12, 0.05
    pts = segment_path(seed)
    w = est.trapezoid_weights(pts)
    A = NARROW.evaluate(pts).T * np.sqrt(w)
    a = np.random.default_rng(seed).uniform(0.1, 0.9, NARROW.m)
    probe = information(pts, np.ones(len(pts)), lambda0, NARROW)
    eps = eps_max * best_sign_pattern(A, probe.Lambda, w)
    info, lam_eps = mismatch(pts, a, eps, lambda0, NARROW)
    need = est.whitened_norm(info.chol, lam_eps)  # what a threshold must cover (Lemma 1)
    p = params(phi_eps_max=eps_max, lambda0=lambda0)
    assert need > 1.05 * est.dead_zone_threshold(info, p)
    assert need <= est.safe_threshold(info, p)
    assert est.dead_zone_threshold(info, p) <= est.safe_threshold(info, p)


def test_the_verbatim_prior_term_is_short_by_up_to_sqrt_m():
    """Gap 1: |Lambda^-1/2 Lambda_0 a| reaches sqrt(m) a_max |Lambda^-1/2 Lambda_0| in directions the path
    never excited; with phi representable (phi_eps = 0) and a at a_max, eq 12's prior term falls short."""
    pts = tour_path(2, centres=3)
    a = np.full(M, 1.0)
    info, lam_eps = mismatch(pts, a, np.zeros(len(pts)))
    p = params(phi_eps_max=0.0)
    need = est.whitened_norm(info.chol, lam_eps)
    assert need > 3 * est.dead_zone_threshold(info, p)
    assert need <= est.safe_threshold(info, p)
    a_tilde, x = adversarial_state(info, lam_eps, 2 * est.dead_zone_threshold(info, p))
    b = est.dead_zone(x, info, p)
    assert np.linalg.norm(b) > 0 and float(a_tilde @ b) < 0  # V would increase, with phi representable
    assert np.all(est.dead_zone(x, info, replace(p, dead_zone="safe")) == 0.0)


def adversarial_state(info: est.Information, lam_eps: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(a_tilde, x) with Lambda^-1/2 x = t w / |w|, w = Lambda^-1/2 lambda_eps: the direction where
    a_tilde^T x = t (t - |w|) is most negative for |Lambda^-1/2 x| = t."""
    root, inv_root = root_and_inverse_root(info.Lambda)
    w = inv_root @ lam_eps
    z = t * w / np.linalg.norm(w)
    return inv_root @ (z - w), root @ z


def test_the_verbatim_dead_zone_can_oppose_the_parameter_error_and_the_safe_one_cannot():
    lambda0, eps_max = 1e-12, 0.05
    pts = segment_path(4)
    w = est.trapezoid_weights(pts)
    A = NARROW.evaluate(pts).T * np.sqrt(w)
    a = np.random.default_rng(3).uniform(0.1, 0.9, NARROW.m)
    eps = eps_max * best_sign_pattern(A, information(pts, np.ones(len(pts)), lambda0, NARROW).Lambda, w)
    info, lam_eps = mismatch(pts, a, eps, lambda0, NARROW)
    verbatim = params(phi_eps_max=eps_max, lambda0=lambda0)
    safe = replace(verbatim, dead_zone="safe")
    need = est.whitened_norm(info.chol, lam_eps)
    t_verbatim = est.dead_zone_threshold(info, verbatim)
    assert t_verbatim < need
    a_tilde, x = adversarial_state(info, lam_eps, (t_verbatim + need) / 2)
    assert np.allclose(info.Lambda @ a_tilde + lam_eps, x, atol=1e-9 * np.linalg.norm(x))
    b = est.dead_zone(x, info, verbatim)
    assert np.linalg.norm(b) > 0 and float(a_tilde @ b) < 0  # V would increase
    assert np.all(est.dead_zone(x, info, safe) == 0.0)


@given(
    seed=st.integers(0, 10_000),
    eps_max=st.floats(1e-3, 0.5),
    lambda0=st.sampled_from([1e-12, 1e-6, 1e-3]),
    stretch=st.floats(1.0, 3.0),
    pattern=st.sampled_from(["exhaustive", "iterated", "random", "constant", "zero"]),
)
def test_the_safe_dead_zone_never_opposes_the_parameter_error(seed, eps_max, lambda0, stretch, pattern):
    """a_tilde^T B_dz >= 0 whenever B_dz != 0, for a in the box, |phi_eps| <= phi_eps_max at the samples and
    a_tilde anywhere: on the worst direction just above the threshold, and at random."""
    rng = np.random.default_rng(seed)
    basis = NARROW if pattern == "exhaustive" else BASIS
    pts = segment_path(seed, 12) if pattern == "exhaustive" else tour_path(seed, centres=int(rng.integers(2, 12)))
    w = est.trapezoid_weights(pts)
    a = rng.uniform(1e-3, 1.0, basis.m)
    A = basis.evaluate(pts).T * np.sqrt(w)
    probe = information(pts, np.ones(len(pts)), lambda0, basis).Lambda
    if pattern == "exhaustive":
        eps = eps_max * best_sign_pattern(A, probe, w)
    elif pattern == "iterated":
        eps = eps_max * worst_sign_pattern(A, probe, iterations=10)
    elif pattern == "random":
        eps = rng.uniform(-eps_max, eps_max, len(pts))
    else:
        eps = np.full(len(pts), eps_max if pattern == "constant" else 0.0)
    info, lam_eps = mismatch(pts, a, eps, lambda0, basis)
    p = params(phi_eps_max=eps_max, lambda0=lambda0, dead_zone="safe")
    threshold = est.safe_threshold(info, p)
    candidates = [adversarial_state(info, lam_eps, threshold * stretch)]
    candidates += [(d, info.Lambda @ d + lam_eps) for d in rng.normal(0, 10 ** rng.uniform(-4, 1), (20, basis.m))]
    for a_tilde, x in candidates:
        b = est.dead_zone(x, info, p)
        if np.any(b != 0.0):
            assert float(a_tilde @ b) >= -1e-9 * np.linalg.norm(a_tilde) * np.linalg.norm(b)


# ----------------------------------------------------------------------------- the other variants


def test_the_l2_threshold_is_the_residual_of_the_robots_own_regularised_fit():
    rng = np.random.default_rng(4)
    pts = tour_path(4)
    values = rng.uniform(0.05, 1.0, len(pts))
    info = information(pts, values)
    w = est.trapezoid_weights(pts)
    K = BASIS.evaluate(pts)
    # min_a sum w (K a - phi)^2 + lambda0 |a|^2, by least squares on the stacked system
    design = np.vstack([K * np.sqrt(w)[:, None], math.sqrt(1e-6) * np.eye(M)])
    target = np.concatenate([values * np.sqrt(w), np.zeros(M)])
    fit, *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = float(np.sum((design @ fit - target) ** 2))
    p = params(dead_zone="l2")
    prior = M * 1e-6 * 1.0**2  # m lambda0 a_max^2: what the prior part of a common a's residual can reach
    assert est.l2_threshold(info, p) == pytest.approx(math.sqrt(residual + prior), rel=1e-6)
    a = rng.uniform(0.1, 0.9, M)
    exact_info = information(pts, K @ a)
    # a field the basis represents leaves only the regularisation, at most lambda0 |a|^2, and the prior term
    assert est.l2_threshold(exact_info, p) <= math.sqrt(1e-6 * float(a @ a) + prior) + 1e-6
    assert est.l2_threshold(exact_info, p) < 0.1 * est.l2_threshold(info, p)
    # never wider than sqrt(l phi_eps_max^2 + 2 m lambda0 a_max^2) when |phi_eps| <= phi_eps_max along the path
    eps = 0.05 * np.sign(rng.normal(size=len(pts)))
    info_eps, _ = mismatch(pts, a, eps)
    assert est.l2_threshold(info_eps, p) <= math.sqrt(info_eps.length * 0.05**2 + 2 * prior) * (1 + 1e-9)


def test_leakage_converges_to_the_regularised_fit_towards_a_min():
    rng = np.random.default_rng(5)
    pts = np.vstack([tour_path(s, centres=12) for s in range(4)])
    info = information(pts, rng.uniform(0.2, 0.6, len(pts)))
    none = est.Neighbours.of([], M)
    moments = CellMoments(mass=0.0, centroid=np.zeros(2), wx=np.zeros(M), wy=np.zeros(M))
    p = params(dead_zone="leakage", leakage=0.5, gain=0.0, a_min=-10.0, a_max=10.0, gamma=1.0)
    a = np.zeros(M)
    for _ in range(3000):
        a, _ = est.adapt(a, info, moments, none, p, 0.5)
    expected = np.linalg.solve(info.Lambda + 0.5 * np.eye(M), info.lam + 0.5 * p.a_min)
    assert np.allclose(a, expected, atol=1e-6)
    off, _ = est.pre_law(a, info, moments, none, params(dead_zone="off", gain=0.0, gamma=1.0, zeta=0.0))
    leak, _ = est.pre_law(a, info, moments, none, replace(p, zeta=0.0))
    assert np.allclose(leak, off - 0.5 * (a - p.a_min), rtol=1e-12)


def test_every_variant_has_a_threshold_or_is_the_identity():
    pts = tour_path(6)
    info = information(pts, np.full(len(pts), 0.5))
    x = np.random.default_rng(6).normal(size=M) * 1e-8  # far below any threshold
    for mode in est.DEAD_ZONES:
        b = est.dead_zone(x, info, params(dead_zone=mode))
        assert (b is x) if mode in ("off", "leakage") else np.all(b == 0.0)
