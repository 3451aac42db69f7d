"""Ground truth and theory: the cost (eq 2), the L-infinity-optimal parameters (eqs 5-6) by linear
programming, the near-global optimum by weighted k-means, reconstruction errors and bound (17).

The LP and k-means are slow (seconds) and depend only on the field, the basis and the grids, so
their results are cached on disk, keyed by a hash of exactly those inputs.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from agents.basis import GaussianBasis
from agents.geometry import Geometry, Region, make_geometry, make_region
from protocol.errors import WireError
from protocol.log_records import (
    BasisInfo,
    GridF64,
    RunContext,
)
from protocol.scenario import Scenario
from protocol.wire import decode
from world.sim.basis_fit import resolve_basis
from world.sim.cache import cache_dir, entry_key, load_entry, lp_entry, save_entry
from world.sim.fields import Field, build_field

log = logging.getLogger(__name__)

_LP_TRUNCATE = 1e-12  # basis entries below this fraction of the peak are dropped from the LP matrix


def grid_points(region: Region, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Midpoints of a resolution x resolution grid over Q's box: xs, ys, inside-Q mask, cell area."""
    xmin, xmax, ymin, ymax = region.bounds
    dx, dy = (xmax - xmin) / resolution, (ymax - ymin) / resolution
    xs = xmin + dx * (np.arange(resolution) + 0.5)
    ys = ymin + dy * (np.arange(resolution) + 0.5)
    gx, gy = np.meshgrid(xs, ys)
    inside = region.contains(np.column_stack([gx.ravel(), gy.ravel()]), tol=1e-12).reshape(gx.shape)
    return xs, ys, inside, dx * dy


def sample_points(region: Region, resolution: int) -> np.ndarray:
    """Grid nodes of Q's box (boundary included) that lie in Q, plus points along Q's edges: (P, 2).

    The L-infinity error peaks on the boundary, near the lamps' corner: a grid of cell midpoints
    misses it, and the LP's bound would then be exceeded between its points.
    """
    xmin, xmax, ymin, ymax = region.bounds
    gx, gy = np.meshgrid(np.linspace(xmin, xmax, resolution + 1), np.linspace(ymin, ymax, resolution + 1))
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    nodes = nodes[region.contains(nodes, tol=1e-12)]
    step = min(xmax - xmin, ymax - ymin) / resolution
    edges = []
    v = region.vertices
    for k in range(len(v)):
        a, b = v[k], v[(k + 1) % len(v)]
        count = max(1, math.ceil(np.linalg.norm(b - a) / step))
        t = np.arange(count)[:, None] / count
        edges.append(a + t * (b - a))
    return unique_rows(np.round(np.vstack([nodes, *edges]), 12))


def unique_rows(points: np.ndarray) -> np.ndarray:
    """The distinct rows of ``points`` (P, 2) in lexicographic order: np.unique(points, axis=0), in a fifth of
    its time (measured on 160,000 points: 26 against 136 ms; it sorts rows as opaque bytes)."""
    ordered = points[np.lexsort((points[:, 1], points[:, 0]))]
    keep = np.ones(len(ordered), dtype=bool)
    keep[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    return ordered[keep]


def basis_on_grid(basis: GaussianBasis, a: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    return basis.on_grid(a, basis.factor_x(xs), basis.factor_y(ys))


# ----------------------------------------------------------------------------- the LP of eq 5


@dataclass(frozen=True, eq=False)
class Reconstruction:
    a: np.ndarray  # (m,) the L-infinity-optimal parameters
    eps_lp: float  # max |K^T a - phi| on the LP's points (the LP's objective)
    eps_verified: float  # max |K^T a - phi| on the finer verification points
    l2: float  # L2 norm of K^T a - phi over Q (midpoint rule on the verification grid)
    linf: float  # = eps_verified

    @property
    def phi_eps_max(self) -> float:
        """The bound the robots are given: the larger of the LP's value and the verified one."""
        return max(self.eps_lp, self.eps_verified)


def solve_linf_lp(
    basis: GaussianBasis, field: Field, region: Region, *, a_min: float, a_max: float, resolution: int
) -> tuple[np.ndarray, float]:
    """min_a max_q |K(q)^T a - phi(q)| over the grid, a in [a_min, a_max]^m, with HiGHS."""
    import scipy.sparse as sp  # here: most processes find the solution cached and need no solver
    from scipy.optimize import linprog

    pts = sample_points(region, resolution)
    K = basis.evaluate(pts)
    K[K < _LP_TRUNCATE * basis.scale] = 0.0
    Ks = sp.csr_matrix(K)
    phi = field(pts)
    ones = sp.csr_matrix(np.ones((len(pts), 1)))
    # variables [a (m), t]; K a - t <= phi and -K a - t <= -phi
    A = sp.vstack([sp.hstack([Ks, -ones]), sp.hstack([-Ks, -ones])], format="csr")
    b = np.concatenate([phi, -phi])
    c = np.zeros(basis.m + 1)
    c[-1] = 1.0
    bounds = [(a_min, a_max)] * basis.m + [(0.0, None)]
    res = linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"the L-infinity LP failed: {res.message}")
    a = np.clip(res.x[:-1], a_min, a_max)
    eps = float(np.max(np.abs(Ks @ a - phi)))
    return a, eps


def reconstruction(scenario: Scenario, field: Field, geometry: Geometry) -> Reconstruction:
    e, t = scenario.estimator, scenario.truth
    region, basis = geometry.region, geometry.basis
    lp_pts = sample_points(region, t.lp_resolution)
    key = entry_key(
        b"lp",
        basis.cx,
        basis.cy,
        np.array([basis.sigma, e.a_min, e.a_max, t.lp_resolution]),
        region.vertices,
        lp_pts,
        field(lp_pts),
    )
    path = cache_dir(t.cache_dir) / f"lp-{key}.npz"
    cached = lp_entry(load_entry(path), basis.m, e.a_min, e.a_max)
    if cached is not None:
        a, eps_lp = cached
    else:
        log.info("solving the L-infinity LP on a %d^2 grid (cached afterwards in %s)", t.lp_resolution, path.parent)
        a, eps_lp = solve_linf_lp(basis, field, region, a_min=e.a_min, a_max=e.a_max, resolution=t.lp_resolution)
        save_entry(path, a=a, eps=np.array(eps_lp))
    check = sample_points(region, t.verify_resolution)
    linf = float(np.max(np.abs(basis.value(check, a) - field(check))))
    xs, ys, inside, area = grid_points(region, t.verify_resolution)
    err = (basis_on_grid(basis, a, xs, ys) - field.on_grid(xs, ys))[inside]
    l2 = float(np.sqrt(np.sum(err**2) * area))
    return Reconstruction(a=a, eps_lp=eps_lp, eps_verified=linf, l2=l2, linf=linf)


# ----------------------------------------------------------------------------- cost and k-means


DIRECT_CENTRES_MAX = 32  # above this many centres a k-d tree finds the nearest faster


def coverage_cost(positions: np.ndarray, points: np.ndarray, weights: np.ndarray) -> float:
    """H(P) of eq 2 by the midpoint rule: sum_q 1/2 |q - p_nearest|^2 phi(q) dA (weights = phi dA)."""
    return coverage_costs(positions, points, weights)[0]


def coverage_costs(positions: np.ndarray, points: np.ndarray, *weights: np.ndarray) -> list[float]:
    """H(P) under several densities at once (one nearest-robot search)."""
    if len(positions) > DIRECT_CENTRES_MAX:
        d, _ = cKDTree(positions).query(points)
        d2 = 0.5 * d**2
    else:
        d2 = 0.5 * _running_nearest(points, positions)[1]
    return [float(w @ d2) for w in weights]


@dataclass(frozen=True, eq=False)
class KMeans:
    """Weighted k-means' best placement over the restarts done so far."""

    centres: np.ndarray  # (k, 2)
    cost: float
    restarts: int  # restarts done
    asked: int  # restarts asked for (more than done when a budget cut them)
    rng_state: str  # the generator's state after them (JSON): more restarts can follow
    seconds: float = 0.0  # wall time the call that returned this spent (0 from the cache)
    resumed_from: int = 0  # restarts that call found done already


def weighted_kmeans(
    points: np.ndarray,
    weights: np.ndarray,
    k: int,
    *,
    restarts: int,
    seed: int = 0,
    max_iter: int = 300,
    budget_s: float = math.inf,
    resume: KMeans | None = None,
) -> KMeans:
    """Best of ``restarts`` weighted Lloyd runs from k-means++ starts.

    ``resume``: an earlier call's result, whose restarts count among these. Once ``budget_s`` wall seconds
    have passed, the call stops after the restart under way (so 0 means one more restart; no limit is
    ``math.inf``). The starts come from one generator in order, so the best of the first r restarts is the
    same in one call or in several."""
    started = time.monotonic()
    rng = np.random.default_rng(seed)
    best_cost, best, done = math.inf, points[:k].copy(), 0
    if resume is not None:
        rng.bit_generator.state = generator_state(resume.rng_state)
        best_cost, best, done = resume.cost, resume.centres.copy(), resume.restarts
    p = weights / weights.sum()
    weighted = (weights * points[:, 0], weights * points[:, 1])
    while done < restarts:
        centres = _kmeans_pp(points, p, k, rng)
        labels = None
        for _ in range(max_iter):
            new = nearest_centre(points, centres)
            if labels is not None and np.array_equal(new, labels):
                break
            labels = new
            mass = np.bincount(labels, weights=weights, minlength=k)
            for axis in range(2):
                moment = np.bincount(labels, weights=weighted[axis], minlength=k)
                centres[:, axis] = np.where(mass > 0, moment / np.maximum(mass, 1e-300), centres[:, axis])
        cost = coverage_cost(centres, points, weights)
        if cost < best_cost:
            best_cost, best = cost, centres.copy()
        done += 1
        if time.monotonic() - started >= budget_s:
            break
    state = json.dumps(rng.bit_generator.state)
    seconds = time.monotonic() - started
    return KMeans(best, best_cost, done, restarts, state, seconds, resume.restarts if resume else 0)


def nearest_centre(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of each point's nearest centre (the first on a tie)."""
    if len(centres) > DIRECT_CENTRES_MAX:
        return cKDTree(centres).query(points, workers=-1)[1]
    return _running_nearest(points, centres)[0]


def _running_nearest(points: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nearest centre's index, squared distance to it) of each point, by a running minimum over the centres
    in preallocated arrays, the first centre on a tie. For a run's few robots this beats a k-d tree built per
    call (measured on 40,000 points at 10 centres: 2.6 ms, against 6.5 ms for all the distances at once in
    blocks and 7 to 8 ms for the tree)."""
    x, y = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])
    best, d, dy = np.empty(len(x)), np.empty(len(x)), np.empty(len(x))
    closer = np.empty(len(x), dtype=bool)
    labels = np.zeros(len(x), dtype=np.intp)
    for j, (cx, cy) in enumerate(centres.tolist()):
        out = best if j == 0 else d
        np.subtract(x, cx, out=out)
        np.multiply(out, out, out=out)
        np.subtract(y, cy, out=dy)
        np.multiply(dy, dy, out=dy)
        np.add(out, dy, out=out)
        if j:
            np.less(d, best, out=closer)  # strictly: a tie keeps the earlier centre
            np.copyto(best, d, where=closer)
            labels[closer] = j
    return labels, best


def _kmeans_pp(points: np.ndarray, p: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centres = [points[rng.choice(len(points), p=p)]]
    d2 = ((points - centres[0]) ** 2).sum(axis=1)
    for _ in range(1, k):
        w = p * d2
        total = w.sum()
        idx = rng.choice(len(points), p=w / total) if total > 0 else rng.integers(len(points))
        centres.append(points[idx])
        d2 = np.minimum(d2, ((points - points[idx]) ** 2).sum(axis=1))
    return np.array(centres, dtype=float)


# ----------------------------------------------------------------------------- everything a run needs


@dataclass(frozen=True, eq=False)
class Truth:
    """What the world knows and the robots do not, on the integration grid."""

    field: Field
    geometry: Geometry
    phi_grid: np.ndarray  # (Ny, Nx) true phi
    model_grid: np.ndarray  # (Ny, Nx) K^T a with the optimal a
    points: np.ndarray  # (P, 2) grid points inside Q
    inside: np.ndarray  # (Ny, Nx)
    weights: np.ndarray  # (P,) phi dA at ``points``
    model_weights: np.ndarray  # (P,) K^T a dA
    optimal: Reconstruction
    kmeans: KMeans  # the near-global optimum's reference; no restarts (cost NaN) when not computed

    @property
    def cell_area(self) -> float:
        return self.geometry.grid.cell_area

    @property
    def kmeans_centres(self) -> np.ndarray:
        return self.kmeans.centres

    @property
    def kmeans_cost(self) -> float:
        return self.kmeans.cost


def compute_truth(
    scenario: Scenario, *, base_dir: Path | None = None, geometry: Geometry | None = None, with_kmeans: bool = True
) -> Truth:
    """Everything a run needs to know that the robots do not; ``basis.per_side = "auto"`` is chosen here
    (``world.sim.basis_fit``), and ``resolve_scenario`` then writes the choice into the scenario."""
    if geometry is None:
        field = build_field(scenario.field, make_region(scenario.region.vertices), base_dir=base_dir)
        scenario = resolve_basis(scenario, field=field)
        geometry = make_geometry(scenario)
    else:
        field = build_field(scenario.field, geometry.region, base_dir=base_dir)
    grid = geometry.grid
    phi_grid = field.on_grid(grid.xs, grid.ys)
    optimal = reconstruction(scenario, field, geometry)
    model_grid = basis_on_grid(geometry.basis, optimal.a, grid.xs, grid.ys)
    inside = grid.inside
    points = grid.points[inside.ravel()]
    weights = phi_grid[inside] * grid.cell_area
    kmeans = KMeans(np.zeros((0, 2)), math.nan, 0, 0, "")
    if with_kmeans:
        kmeans = cached_kmeans(scenario, points, weights)
    return Truth(
        field=field,
        geometry=geometry,
        phi_grid=phi_grid,
        model_grid=model_grid,
        points=points,
        inside=inside,
        weights=weights,
        model_weights=model_grid[inside] * grid.cell_area,
        optimal=optimal,
        kmeans=kmeans,
    )


def cached_kmeans(scenario: Scenario, points: np.ndarray, weights: np.ndarray) -> KMeans:
    """The scenario's k-means reference, from the cache or computed (within ``truth.kmeans_budget_s`` wall
    seconds) and cached. A cached result cut short by a budget is used as it is, unless the budget is 0
    (none): then its remaining restarts run, from where it stopped."""
    n, restarts = scenario.robots.count, scenario.truth.kmeans_restarts
    budget_s = scenario.truth.kmeans_budget_s or math.inf
    key = entry_key(b"kmeans", points, weights, np.array([n, restarts]))
    path = cache_dir(scenario.truth.cache_dir) / f"kmeans-{key}.npz"
    cached = _load_kmeans(path, points, weights, n, restarts)
    if cached is not None and (cached.restarts >= restarts or budget_s < math.inf):
        return cached
    if cached is None:
        limit = f", at most {budget_s:g} s" if budget_s < math.inf else ""
        log.info("weighted k-means: %d restarts%s (cached afterwards)", restarts, limit)
    else:
        log.info(
            "weighted k-means: restarts %d to %d (the cache holds the first %d)",
            cached.restarts + 1,
            restarts,
            cached.restarts,
        )
    result = weighted_kmeans(points, weights, n, restarts=restarts, budget_s=budget_s, resume=cached)
    save_entry(
        path,
        centres=result.centres,
        cost=np.array(result.cost),
        restarts=np.array(result.restarts),
        rng_state=np.array(result.rng_state),
    )
    if result.restarts < restarts:
        log.warning(
            "weighted k-means: %d of %d restarts within truth.kmeans_budget_s = %g s; the reference is the best "
            "of those (cached; a run with truth.kmeans_budget_s = 0 does the rest)",
            result.restarts,
            restarts,
            budget_s,
        )
    return result


def generator_state(text: str) -> dict[str, Any]:
    """A generator state kept as JSON in the cache, strictly decoded (WireError for anything not an object)."""
    return decode(dict[str, Any], text.encode())


def _load_kmeans(path: Path, points: np.ndarray, weights: np.ndarray, k: int, restarts: int) -> KMeans | None:
    """A cached k-means result; None when missing or damaged (it is then computed again): its cost must be
    its centres' cost here, and a cut one's generator state must be one to go on from. An entry without
    a restart count predates the budget: it holds all of them."""
    cached = load_entry(path)
    if cached is None:
        return None
    try:
        centres, cost = np.asarray(cached["centres"], dtype=float), float(cached["cost"])
        done = int(cached["restarts"]) if "restarts" in cached else restarts
        state = str(cached["rng_state"]) if "rng_state" in cached else ""
        if done < restarts:
            np.random.default_rng().bit_generator.state = generator_state(state)  # resumable, or damaged
    except (KeyError, TypeError, ValueError, OverflowError, WireError):
        return None
    if centres.shape != (k, 2) or not np.isfinite(centres).all() or done < 1 or not math.isfinite(cost):
        return None
    if not math.isclose(cost, coverage_cost(centres, points, weights), rel_tol=1e-9):
        return None
    return KMeans(centres, cost, min(done, restarts), restarts, state)


# ----------------------------------------------------------------------------- per-sample metrics


def reconstruction_errors(truth: Truth, phi_hat_grid: np.ndarray) -> dict[str, float]:
    """L-infinity and L2 of phi_hat - phi and of phi_hat - K^T a over Q, from phi_hat on the integration
    grid (Ny, Nx)."""
    g = truth.geometry.grid
    phi_hat = phi_hat_grid[truth.inside]
    e_true = phi_hat - truth.phi_grid[truth.inside]
    e_opt = phi_hat - truth.model_grid[truth.inside]
    area = g.cell_area
    return {
        "linf": float(np.max(np.abs(e_true))),
        "l2": float(np.sqrt(np.sum(e_true**2) * area)),
        "linf_opt": float(np.max(np.abs(e_opt))),
        "l2_opt": float(np.sqrt(np.sum(e_opt**2) * area)),
    }


def run_context(truth: Truth) -> RunContext:
    """What a run's log attaches: the true field and the optimal reconstruction on the integration grid,
    and the basis with the LP's figures."""
    g = truth.geometry
    basis = BasisInfo(
        cx=g.basis.cx,
        cy=g.basis.cy,
        sigma=g.basis.sigma,
        scale=g.basis.scale,
        grid_x=g.grid.xs,
        grid_y=g.grid.ys,
        region=g.region.vertices,
        a_optimal=truth.optimal.a,
        phi_eps_max=truth.optimal.phi_eps_max,
        optimal_l2=truth.optimal.l2,
        kmeans_cost=truth.kmeans_cost if math.isfinite(truth.kmeans_cost) else None,
        kmeans_restarts=truth.kmeans.restarts or None,
        kmeans_restarts_asked=truth.kmeans.asked or None,
    )
    return RunContext(basis=basis, phi=GridF64.of(truth.phi_grid), phi_optimal=GridF64.of(truth.model_grid))
