"""Online function approximation: path integrals (eq 7), the dead zone (eq 12), the adaptation law (eq 9)
and its projection (eqs 10-11). Pure functions over numpy arrays.

The dead zone comes in variants (``EstimatorParams.dead_zone``), each a threshold function below:
``verbatim`` (eq 12 as printed, the default), ``safe`` (a threshold that follows from a correct argument),
``l2`` (sized from the L2 residual of the robot's own fit), ``leakage`` (no dead zone, sigma-modification
towards a_min) and ``off`` (B(x) = x, projection alone). docs/dead-zone.md derives them.

The dead zone needs |Lambda^-1/2 x| and the spectral norms |Lambda^1/2| and |Lambda^-1/2 Lambda_0|.
With Lambda = L L^T (Cholesky), |Lambda^-1/2 x| = |L^-1 x|: one triangular solve. With
Lambda_0 = lambda0 I the norms need only the extreme eigenvalues of Lambda, found by power and inverse
iteration warm-started from the previous step (Lambda changes slowly), a few iterations per tick,
never by a full eigensolve.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from agents.basis import GaussianBasis
from agents.geometry import CellMoments
from agents.lapack import fblas as blas
from agents.lapack import flapack as lapack

_EIG_RTOL = 1e-8
# Lambda changes little per tick, so warm-started iterations track its extreme eigenvalues cheaply.
# They cannot see a different eigenvector overtake the tracked one (its component may have decayed to
# nothing), so the extremes and their vectors come from LAPACK every _EXACT_EVERY updates, and
# whenever trace(Lambda) has grown by _EXACT_GROWTH since the last exact solve (early in a tour), but
# at most every _EXACT_SPACING updates.
_POWER_ITER_PER_STEP = 2  # the exact solves every few updates re-seed the vectors
_INVERSE_ITER_PER_STEP = 1  # each costs two triangular solves
_EXACT_EVERY = 20
_EXACT_GROWTH = 1.1
_EXACT_SPACING = 5  # growth triggers an exact solve at most this often (at first the trace doubles per tick)


@dataclass(frozen=True)
class EstimatorParams:
    a_min: float
    a_max: float
    lambda0: float
    gamma: float
    zeta: float
    gain: float  # k of eq 9
    adaptation_gain: float  # Gamma = adaptation_gain * I
    dead_zone: str  # one of DEAD_ZONES; "off" (B_dz(x) = x) is also the standard algorithm's
    phi_eps_max: float
    courant: float
    max_substeps: int
    leakage: float = 0.0  # sigma of the leakage variant
    consensus_weights: str = "edge"  # "edge": l_ij (eq 9); "perimeter": l_ij / sum_k l_ik (an option, not the paper's)


@dataclass(frozen=True, eq=False)
class Information:
    """Lambda_i (m, m), lambda_i (m,), beta_i (m,) of eq 7, with Lambda's Cholesky factor and extremes."""

    Lambda: np.ndarray
    lam: np.ndarray
    beta: np.ndarray
    chol: np.ndarray  # Fortran-ordered; its lower triangle L has Lambda = L L^T (the rest is scratch)
    lam_max: float
    lam_min: float
    v_max: np.ndarray  # warm starts for the extreme eigenvectors
    v_min: np.ndarray
    beta_norm: float  # |Lambda^-1/2 beta|
    since_exact: int = 0  # refreshes since the extremes were last solved exactly
    trace_at_exact: float = 0.0
    length: float = 0.0  # l_i, the path length integrated so far (the sum of the path weights)
    energy: float = 0.0  # the integral of phi^2 along the path
    lam_norm: float = 0.0  # |Lambda^-1/2 lambda|


def initial_information(m: int, lambda0: float) -> Information:
    ones = np.full(m, 1.0 / math.sqrt(m))
    Lambda = lambda0 * np.eye(m)
    return Information(
        Lambda=Lambda,
        lam=np.zeros(m),
        beta=np.zeros(m),
        chol=cholesky(Lambda),
        lam_max=lambda0,
        lam_min=lambda0,
        v_max=ones,
        v_min=ones.copy(),
        beta_norm=0.0,
        trace_at_exact=lambda0 * m,
    )


def trapezoid_weights(points: np.ndarray) -> np.ndarray:
    """Path weights (k,) of the trapezoid rule along the polyline through ``points`` (k, 2)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    w = np.zeros(len(points))
    w[:-1] += seg / 2
    w[1:] += seg / 2
    return w


def accumulate_path(info: Information, basis: GaussianBasis, points: np.ndarray, values: np.ndarray) -> Information:
    """Integrate eq 7 along the polyline ``points`` (k, 2) with sensor readings ``values`` (k,).

    The differential form |p_dot| ds: a path travelled twice counts twice, standing still adds nothing.
    """
    w = trapezoid_weights(points)
    if not np.any(w > 0):
        return info
    K = basis.evaluate(points)  # (k, m)
    Kw = K * w[:, None]
    Lambda = K.T @ Kw
    Lambda += info.Lambda  # in place: one (m, m) array made per step, not two (the same sums)
    lam = info.lam + Kw.T @ values
    beta = info.beta + Kw.sum(axis=0)
    return _refresh(
        info, Lambda, lam, beta, length=info.length + float(w.sum()), energy=info.energy + float(w @ (values * values))
    )


def cholesky(Lambda: np.ndarray) -> np.ndarray:
    """LAPACK's dpotrf called directly (scipy.linalg's wrappers cost more than the solves here).

    Lambda is symmetric, so its C-ordered buffer read as Fortran order is Lambda again: no copy.
    """
    chol, status = lapack.dpotrf(Lambda.T, lower=1, clean=0)
    if status != 0:
        raise np.linalg.LinAlgError(f"Lambda is not positive definite (dpotrf info {status})")
    return chol


def whitened_norm(chol: np.ndarray, x: np.ndarray) -> float:
    """|Lambda^-1/2 x| = |L^-1 x|."""
    z = blas.dtrsv(chol, x, lower=1)
    return math.sqrt(float(z @ z))


def _refresh(
    info: Information,
    Lambda: np.ndarray,
    lam: np.ndarray,
    beta: np.ndarray,
    *,
    length: float | None = None,
    energy: float | None = None,
) -> Information:
    chol = cholesky(Lambda)
    since, trace_at = info.since_exact + 1, info.trace_at_exact
    trace = float(np.trace(Lambda))
    if since >= _EXACT_EVERY or (since >= _EXACT_SPACING and trace > _EXACT_GROWTH * trace_at):
        (lam_min, lam_max), (v_min, v_max) = exact_extremes(Lambda)
        since, trace_at = 0, trace
    else:
        lam_max, v_max = _power_max(Lambda, info.v_max)
        lam_min, v_min = _inverse_min(chol, info.v_min)
    beta_norm = whitened_norm(chol, beta)
    return Information(
        Lambda=Lambda,
        lam=lam,
        beta=beta,
        chol=chol,
        lam_max=lam_max,
        lam_min=lam_min,
        v_max=v_max,
        v_min=v_min,
        beta_norm=beta_norm,
        since_exact=since,
        trace_at_exact=trace_at,
        length=info.length if length is None else length,
        energy=info.energy if energy is None else energy,
        lam_norm=whitened_norm(chol, lam),
    )


_APPLY_WORK = 2 * 64  # dormqr's workspace: the two columns times its block size


def exact_extremes(A: np.ndarray) -> tuple[tuple[float, float], tuple[np.ndarray, np.ndarray]]:
    """Smallest and largest eigenvalue of symmetric A with their vectors, from one reduction to tridiagonal
    form T = Q^T A Q (dsytrd): the two extreme eigenpairs of T, and Q applied to the two vectors (dormqr).
    About 0.6x the time of two dsyevr calls, which reduce A once each (m = 225: 1.8 against 2.8 ms)."""
    m = A.shape[0]
    if m == 1:
        one = np.ones(1)
        return (float(A[0, 0]), float(A[0, 0])), (one, one.copy())
    reflectors, d, e, tau, status = lapack.dsytrd(A.T, lower=1, lwork=_tridiagonal_work(m))
    _check("dsytrd", status)
    values, vectors = np.empty(2), np.empty((m, 2), order="F")
    for k, index in enumerate((1, m)):
        values[k], vectors[:, k] = _tridiagonal_eigenpair(d, e, index)
    # A's vectors are Q z, Q = diag(1, Q') with Q' the product of the reflectors below the subdiagonal
    vectors[1:], _, status = lapack.dormqr("L", "N", reflectors[1:, : m - 1], tau, vectors[1:], lwork=_APPLY_WORK)
    _check("dormqr", status)
    return (float(values[0]), float(values[1])), (vectors[:, 0].copy(), vectors[:, 1].copy())


def _tridiagonal_eigenpair(d: np.ndarray, e: np.ndarray, index: int) -> tuple[float, np.ndarray]:
    """The index-th (from 1) eigenvalue of the tridiagonal T = (d, e) and a unit vector: bisection (dstebz)
    and inverse iteration (dstein); where the eigenvalues cluster so that bisection's first interval fails
    (dstebz info 2, e.g. Lambda_0 = lambda0 I under a low-rank sum), MRRR (dstemr), as dsyevr does."""
    m = d.size
    found, w, block, split, status = lapack.dstebz(d, e, 3, 0.0, 0.0, index, index, 0.0, "B")
    if status == 0 and found >= 1:
        j = int(np.argmin(w[:found]) if index == 1 else np.argmax(w[:found]))  # ties may give several
        z, status = lapack.dstein(d, e, w[j : j + 1], np.full(m, block[j], dtype=block.dtype), split)
        _check("dstein", status)
        return float(w[j]), z[:, 0]
    found, w, z, status = lapack.dstemr(d, np.append(e, 0.0), 3, 0.0, 0.0, index, index, compute_v=1)
    _check("dstemr", status if found == 1 else -1)
    return float(w[0]), z[:, 0]


def _check(routine: str, status: int) -> None:
    if status != 0:
        raise np.linalg.LinAlgError(f"{routine} failed (info {status})")


@functools.cache
def _tridiagonal_work(m: int) -> int:
    """dsytrd's optimal workspace for order m (its blocked algorithm needs more than the default m)."""
    size, status = lapack.dsytrd_lwork(m, lower=1)
    _check("dsytrd_lwork", status)
    return max(m, int(size))


def _power_max(A: np.ndarray, v: np.ndarray) -> tuple[float, np.ndarray]:
    """Largest eigenvalue of a symmetric positive definite A by warm-started power iteration."""
    w = A @ v
    rq = float(v @ w)
    for _ in range(_POWER_ITER_PER_STEP):
        v = w / math.sqrt(float(w @ w))
        w = A @ v
        new = float(v @ w)
        if abs(new - rq) <= _EIG_RTOL * new:
            return new, v
        rq = new
    return rq, v


def _inverse_min(chol: np.ndarray, v: np.ndarray) -> tuple[float, np.ndarray]:
    """Smallest eigenvalue of L L^T by warm-started inverse iteration with the Cholesky factor."""
    rq = math.inf
    for _ in range(_INVERSE_ITER_PER_STEP):
        w, _ = lapack.dpotrs(chol, v, lower=1)
        ww = float(w @ w)
        new = float(v @ w) / ww  # Rayleigh quotient of A at w, since A w = v
        v = w / math.sqrt(ww)
        if abs(new - rq) <= _EIG_RTOL * new:
            return new, v
        rq = new
    return rq, v


def dead_zone_threshold(info: Information, params: EstimatorParams) -> float:
    """eq 12 verbatim: |Lambda^-1/2 beta| phi_eps_max + |Lambda^-1/2 Lambda_0| a_max, the offset inside C(x).

    Guarantees nothing by itself: the paper's argument that a_tilde^T B_dz >= 0 above it needs
    |Lambda^-1/2 (int K phi_eps + Lambda_0 a)| below it, and two steps of that do not follow
    (|a| <= a_max holds only as |a| <= sqrt(m) a_max; a phi_eps that changes sign along the path can make
    |Lambda^-1/2 int K phi_eps| exceed |Lambda^-1/2 beta| phi_eps_max). The default, kept as printed.
    """
    return info.beta_norm * params.phi_eps_max + params.lambda0 * params.a_max / math.sqrt(info.lam_min)


def prior_term(info: Information, params: EstimatorParams) -> float:
    """sqrt(m) a_max |Lambda^-1/2 Lambda_0| = sqrt(m) a_max lambda0 / sqrt(lambda_min): a bound on
    |Lambda^-1/2 Lambda_0 a| for every a in [a_min, a_max]^m (m = the basis size)."""
    return math.sqrt(info.lam.size) * params.a_max * params.lambda0 / math.sqrt(info.lam_min)


def safe_threshold(info: Information, params: EstimatorParams) -> float:
    """The smaller of two bounds on |Lambda^-1/2 (int K phi_eps ds + Lambda_0 a)|, l_i the path length so far:
    sqrt(l_i) phi_eps_max + sqrt(m) a_max |Lambda^-1/2 Lambda_0| and sqrt(l_i phi_eps_max^2 + m lambda0 a_max^2).

    Guarantee: if |phi_eps| <= phi_eps_max at every point the robot sampled, then C(x) >= 0 implies
    a_tilde^T x >= 0, so the dead-zone term of the Lyapunov derivative (19) is non-negative and V does not
    increase (docs/dead-zone.md). Never below the verbatim threshold's first term (|Lambda^-1/2 beta| <=
    sqrt(l_i)): safety costs a wider band, and like verbatim it needs phi_eps_max.
    """
    eps2 = info.length * params.phi_eps_max * params.phi_eps_max
    joint = math.sqrt(eps2 + info.lam.size * params.lambda0 * params.a_max * params.a_max)
    return min(math.sqrt(eps2) + prior_term(info, params), joint)


def l2_threshold(info: Information, params: EstimatorParams) -> float:
    """sqrt(r_i^2 + m lambda0 a_max^2), r_i the L2 residual of the robot's own regularised fit along its path:
    r_i^2 = min_a int (K^T a - phi)^2 ds + a^T Lambda_0 a = int phi^2 ds - lambda^T Lambda^-1 lambda.

    A threshold T is safe for a comparison vector a when T^2 >= int phi_eps^2 ds + a^T Lambda_0 a, the
    regularised path residual of a (docs/dead-zone.md, Lemma 2'). ``safe`` bounds its path part by the
    worst case l_i phi_eps_max^2; this variant puts in the smallest value the path part can take, which
    the robot measures, and keeps the bound m lambda0 a_max^2 on the prior part (a common a need not be
    small where the robot's path never went). No phi_eps_max is needed. Guarantee: parameters in
    [a_min, a_max]^m (projection), and the sign argument for every a whose path residual is at most r_i^2;
    adaptation stops once the path's excess residual over its own fit is below T^2, so the path error
    settles within about sqrt(2) of the fit's and the consensus term then has nothing to fight.
    """
    prior = info.lam.size * params.lambda0 * params.a_max * params.a_max
    return math.sqrt(max(0.0, info.energy - info.lam_norm * info.lam_norm) + prior)


THRESHOLDS: dict[str, Callable[[Information, EstimatorParams], float]] = {
    "verbatim": dead_zone_threshold,
    "safe": safe_threshold,
    "l2": l2_threshold,
}
DEAD_ZONES = (*THRESHOLDS, "leakage", "off")


def leakage_term(a_hat: np.ndarray, params: EstimatorParams) -> np.ndarray:
    """sigma (a_hat - a_min 1) (m,): the sigma-modification of the leakage variant, subtracted from eq 9.

    Guarantee, with B_dz(x) = x: the Lyapunov derivative gains -sigma a_tilde^T (a_tilde + a - a_min) and
    the parameter term -gamma a_tilde^T (Lambda a_tilde + lambda_eps), so V decreases whenever
    |a_tilde| > (gamma |lambda_eps| + sigma |a - a_min|) / (gamma lambda_min(Lambda) + sigma): the errors are
    ultimately bounded without knowing phi_eps_max. With Lambda held fixed the law is a strictly stable
    linear system, converging to the minimiser of the path's fit error plus (sigma / gamma) |a - a_min|^2:
    its cost is that bias, small where the path excites the basis (gamma lambda >> sigma).
    """
    return params.leakage * (a_hat - params.a_min)


def dead_zone(x: np.ndarray, info: Information, params: EstimatorParams) -> np.ndarray:
    """B_dz(x) (m,) -> (m,) of eq 12 with the variant's threshold, or x itself for "off" and "leakage"."""
    if params.dead_zone not in THRESHOLDS:
        return x
    scale = dead_zone_gain(x, info, params)
    return x * scale if scale > 0.0 else np.zeros_like(x)


def dead_zone_gain(x: np.ndarray, info: Information, params: EstimatorParams) -> float:
    """C(x) / |x| when C(x) >= 0, else 0; exactly zero below the threshold.

    C(x) = |Lambda^1/2| (|Lambda^-1/2 x| - threshold), the variant's threshold.
    """
    xn = math.sqrt(float(x @ x))
    if xn == 0.0:
        return 0.0
    c = math.sqrt(info.lam_max) * (whitened_norm(info.chol, x) - THRESHOLDS[params.dead_zone](info, params))
    return c / xn if c >= 0.0 else 0.0


@dataclass(frozen=True, eq=False)
class Neighbours:
    """The neighbours entering eq 9: shared edge lengths l_ij (k,) and their parameters (k, m)."""

    lengths: np.ndarray
    params: np.ndarray

    @classmethod
    def of(cls, pairs: Sequence[tuple[float, np.ndarray]], m: int) -> Neighbours:
        if not pairs:
            return cls(np.zeros(0), np.zeros((0, m)))
        return cls(np.array([length for length, _ in pairs]), np.array([a for _, a in pairs]))


def perimeter_weights(neighbours: Neighbours) -> Neighbours:
    """The option ``estimator.consensus_weights = "perimeter"``: each l_ij divided by the robot's shared perimeter
    sum_k l_ik, so a robot's weights sum to one whatever the size of its cell (eq 9's l_ij shrink like
    1/sqrt(n)). The weights are no longer symmetric (l_ij / P_i against l_ij / P_j): consensus still holds on a
    connected graph, since P^-1 L has the spectrum of the symmetric P^-1/2 L P^-1/2, but the proof of Theorem 1,
    which needs the symmetric Laplacian L in (19), no longer covers the consensus term."""
    total = float(neighbours.lengths.sum())
    if total <= 0.0:
        return neighbours
    return Neighbours(neighbours.lengths / total, neighbours.params)


def consensus_neighbours(pairs: Sequence[tuple[float, np.ndarray]], m: int, weights: str) -> Neighbours:
    """The neighbours of eq 9 from (l_ij, a_j) pairs, weighted as ``estimator.consensus_weights`` says."""
    neighbours = Neighbours.of(pairs, m)
    return perimeter_weights(neighbours) if weights == "perimeter" else neighbours


def consensus_term(a_hat: np.ndarray, neighbours: Neighbours) -> np.ndarray:
    """sum_j l_ij (a_i - a_j)."""
    return float(neighbours.lengths.sum()) * a_hat - neighbours.lengths @ neighbours.params


def centroid_term(a_hat: np.ndarray, moments: CellMoments) -> np.ndarray:
    """F_i a_i with F_i of eq 8, never formed: F a = (wx (wx.a) + wy (wy.a)) / M_hat."""
    if moments.mass <= 0.0:
        return np.zeros_like(a_hat)
    return (moments.wx * float(moments.wx @ a_hat) + moments.wy * float(moments.wy @ a_hat)) / moments.mass


def projection_mask(a_hat: np.ndarray, pre: np.ndarray, params: EstimatorParams) -> np.ndarray:
    """I_proj of eq 10 as a bool vector: True where the pre-law would push a bound outward."""
    return ((a_hat <= params.a_min) & (pre < 0.0)) | ((a_hat >= params.a_max) & (pre > 0.0))


def pre_law(
    a_hat: np.ndarray, info: Information, moments: CellMoments, neighbours: Neighbours, params: EstimatorParams
) -> tuple[np.ndarray, float]:
    """a_hat_pre_dot of eq 9, and the dead zone's gain C(x)/|x| (1 when the dead zone is off)."""
    x = info.Lambda @ a_hat - info.lam
    gain = dead_zone_gain(x, info, params) if params.dead_zone in THRESHOLDS else 1.0
    pre = (-params.gamma * gain) * x - params.zeta * consensus_term(a_hat, neighbours)
    pre = pre - params.gain * centroid_term(a_hat, moments)
    if params.dead_zone == "leakage":
        pre = pre - leakage_term(a_hat, params)
    return pre, gain


def projected_rate(a_hat: np.ndarray, pre: np.ndarray, params: EstimatorParams) -> np.ndarray:
    """eq 11 with diagonal Gamma: the pre-law with the outward components removed."""
    return params.adaptation_gain * np.where(projection_mask(a_hat, pre, params), 0.0, pre)


def stiffness(
    info: Information, moments: CellMoments, neighbours: Neighbours, params: EstimatorParams, dead_zone_gain_now: float
) -> float:
    """A bound on the adaptation law's rate (1/s), used to choose the sub-step.

    The dead-zone term's Jacobian is at most lambda_max(Lambda) along x and C(x)/|x| lambda_max across it.
    """
    dz = info.lam_max * max(1.0, dead_zone_gain_now)
    consensus = float(neighbours.lengths.sum())
    centroid = 0.0
    if moments.mass > 0:
        centroid = float(moments.wx @ moments.wx + moments.wy @ moments.wy) / moments.mass
    rate = params.gamma * dz + params.zeta * consensus + params.gain * centroid
    if params.dead_zone == "leakage":
        rate += params.leakage
    return params.adaptation_gain * rate


def adapt(
    a_hat: np.ndarray,
    info: Information,
    moments: CellMoments,
    neighbours: Neighbours,
    params: EstimatorParams,
    duration: float,
) -> tuple[np.ndarray, int]:
    """Integrate eqs 9-11 over ``duration`` with explicit sub-steps; returns (a_hat, sub-steps used).

    Lambda, lambda, the cell moments and the neighbours' parameters are held for the tick; each
    sub-step ends with a clip to [a_min, a_max], the discrete form of the projection.
    """
    if duration <= 0.0:
        return a_hat, 0
    pre, gain = pre_law(a_hat, info, moments, neighbours, params)
    rate = stiffness(info, moments, neighbours, params, gain)
    steps = min(params.max_substeps, max(1, math.ceil(duration * rate / params.courant)))
    h = duration / steps
    a = a_hat
    for step in range(steps):
        if step:
            pre, _ = pre_law(a, info, moments, neighbours, params)
        a = np.clip(a + h * projected_rate(a, pre, params), params.a_min, params.a_max)
    return a, steps
