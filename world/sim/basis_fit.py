"""How well a basis size fits the field: per centres per side, the L-infinity LP's phi_eps_max and L2 (eq 5)
and the median time of one robot's control step; the choice behind ``basis.per_side = "auto"``; and the
warning a run gives when phi_eps_max is large against the field's range.

The step time is measured here, now, by driving one robot's core (``agents.core``) along the start of its
tour among fixed neighbours: the same code a run executes, so it scales with m as a run does.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, replace

import numpy as np

from agents import core
from agents.geometry import Geometry, Region, make_geometry, make_region, voronoi_cell
from agents.tour import plan_tour
from protocol.config import replace_in
from protocol.records import CommandMsg, Observation, RobotStateMsg
from protocol.scenario import Scenario
from world.sim.fields import Field, build_field

AUTO_SIZES = (5, 40)  # per_side = "auto" searches this range, coarse steps of 5 first
COARSE_STEP = 5
WARN_FRACTION = 0.1  # runs warn when phi_eps_max exceeds this fraction of phi's range
TIMED_STEPS = 40


@dataclass(frozen=True)
class SizeFit:
    """One basis size: its LP figures and (if measured) its control-step time."""

    per_side: int
    m: int
    phi_eps_max: float  # the bound the robots would get (LP's value or the verified one, the larger)
    eps_lp: float  # the LP's objective on its own grid
    l2: float  # L2 of the LP reconstruction's error over Q
    step_s: float = math.nan  # median control step (s), NaN when not measured


def field_range(field: Field, region: Region, *, resolution: int = 400) -> float:
    """max phi - min phi over Q, on a grid of ``resolution`` per side."""
    xmin, xmax, ymin, ymax = region.bounds
    gx, gy = np.meshgrid(np.linspace(xmin, xmax, resolution), np.linspace(ymin, ymax, resolution))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    values = field(pts[region.contains(pts)])
    return float(values.max() - values.min())


def sized(scenario: Scenario, per_side: int) -> Scenario:
    return replace_in(scenario, **{"basis.per_side": per_side})


def fit_size(scenario: Scenario, field: Field, per_side: int, *, timed: bool = True) -> SizeFit:
    """The LP (cached on disk) and, if ``timed``, the control-step time for ``per_side`` centres per side."""
    from world.sim.truth import reconstruction  # truth resolves "auto" through this module

    s = sized(scenario, per_side)
    geometry = make_geometry(s)
    rec = reconstruction(s, field, geometry)
    step = control_step_seconds(s, geometry, field, phi_eps_max=rec.phi_eps_max) if timed else math.nan
    return SizeFit(
        per_side=per_side, m=geometry.basis.m, phi_eps_max=rec.phi_eps_max, eps_lp=rec.eps_lp, l2=rec.l2, step_s=step
    )


def lattice(region: Region, n: int) -> np.ndarray:
    """n points (n, 2) of a square lattice over Q's box that lie in Q, nearest Q's centre first."""
    xmin, xmax, ymin, ymax = region.bounds
    side = math.ceil(math.sqrt(n))
    while True:
        u = (np.arange(side) + 0.5) / side
        gx, gy = np.meshgrid(xmin + u * (xmax - xmin), ymin + u * (ymax - ymin))
        pts = np.column_stack([gx.ravel(), gy.ravel()])
        pts = pts[region.contains(pts, tol=0.0)]
        if len(pts) >= n:
            centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
            order = np.argsort(np.linalg.norm(pts - centre, axis=1), kind="stable")
            return pts[order[:n]]
        side += 1


def control_step_seconds(
    scenario: Scenario, geometry: Geometry, field: Field, *, phi_eps_max: float, steps: int = TIMED_STEPS
) -> float:
    """Median wall time (s) of robot 0's control step (``core.on_observation``) over ``steps`` steps along
    the start of its tour, its n - 1 neighbours fixed on a lattice and known to it."""
    params = core.make_params(scenario, 0, phi_eps_max, geometry=geometry, algorithm="robust")
    positions = lattice(geometry.region, params.n)
    p = positions[0]
    cell = voronoi_cell(geometry.region, p, {j: positions[j] for j in range(1, params.n)})
    neighbours = tuple(sorted(j for j, length in cell.edge_lengths().items() if length > 0))
    state = core.initial_state(params)

    def observe(state, tick: int, point: np.ndarray):
        sample = np.array([[point[0], point[1], float(field(point[None, :])[0])]])
        obs = Observation(
            robot=0, seq=tick, stamp=tick * params.dt, tick=tick, position=point, samples=sample, neighbours=neighbours
        )
        return core.on_observation(params, state, obs, tick * params.dt)

    state, _ = observe(state, 0, p)
    for j in neighbours:
        msg = RobotStateMsg(
            robot=j,
            seq=0,
            stamp=0.0,
            tick=0,
            position=positions[j],
            a_hat=state.a_hat,
            mode=0,
            phase="partition",
            used=(),
            centroid=positions[j],
            lam_max=1.0,
            lam_min=1.0,
            beta_norm=0.0,
            mass=0.0,
        )
        state, _ = core.on_message(params, state, msg)
    mine = params.tour_centres[cell.contains(params.tour_centres)]
    state = replace(state, phase="tour", tour=mine[plan_tour(p, mine)], tour_index=0)
    times = []
    for tick in range(1, steps + 1):
        started = time.perf_counter()
        state, out = observe(state, tick, p)
        times.append(time.perf_counter() - started)
        velocity = next(m.velocity for m in out if isinstance(m, CommandMsg))
        p = geometry.region.clamp(p + params.dt * np.asarray(velocity))
    return statistics.median(times)


def choose_per_side(scenario: Scenario, field: Field) -> tuple[int, list[SizeFit], str]:
    """The smallest per side in AUTO_SIZES whose phi_eps_max is at most ``basis.auto_target`` of phi's range and
    whose control step is within ``basis.auto_step_budget``: coarse steps of 5, then one by one below the
    first coarse size that fits. Returns (per side, the sizes tried, why)."""
    b = scenario.basis
    spread = field_range(field, make_region(scenario.region.vertices))
    target = b.auto_target * spread
    tried: list[SizeFit] = []
    previous = AUTO_SIZES[0] - 1
    for size in range(AUTO_SIZES[0], AUTO_SIZES[1] + 1, COARSE_STEP):
        fit = fit_size(scenario, field, size)
        tried.append(fit)
        if fit.step_s > b.auto_step_budget:
            break
        if fit.phi_eps_max <= target:
            for finer in range(previous + 1, size):
                candidate = fit_size(scenario, field, finer)
                tried.append(candidate)
                if candidate.phi_eps_max <= target and candidate.step_s <= b.auto_step_budget:
                    return finer, tried, _why(candidate, target, spread, b.auto_step_budget)
            return size, tried, _why(fit, target, spread, b.auto_step_budget)
        previous = size
    within = [f for f in tried if f.step_s <= b.auto_step_budget] or tried[:1]
    best = min(within, key=lambda f: f.phi_eps_max)
    return (
        best.per_side,
        tried,
        (
            f"{best.per_side} per side, the closest within the step budget "
            f"({best.phi_eps_max:.3g}, {best.phi_eps_max / spread:.0%} of phi's range): no "
            f"basis from {AUTO_SIZES[0]} to {AUTO_SIZES[1]} per side within "
            f"{1e3 * b.auto_step_budget:.2f} ms fits phi_eps_max under {target:.3g}"
        ),
    )


def _why(fit: SizeFit, target: float, spread: float, budget: float) -> str:
    return (
        f"{fit.per_side} per side: phi_eps_max {fit.phi_eps_max:.3g} <= {target:.3g} "
        f"({fit.phi_eps_max / spread:.0%} of phi's range), control step {1e3 * fit.step_s:.2f} ms "
        f"<= {1e3 * budget:.2f} ms"
    )


def resolve_basis(scenario: Scenario, *, field: Field | None = None, base_dir=None) -> Scenario:
    """The scenario with ``basis.per_side = "auto"`` replaced by its choice (unchanged otherwise)."""
    if scenario.basis.per_side != "auto":
        return scenario
    if field is None:
        field = build_field(scenario.field, make_region(scenario.region.vertices), base_dir=base_dir)
    per_side, _, _ = choose_per_side(scenario, field)
    return sized(scenario, per_side)


def basis_warning(phi_eps_max: float, spread: float, *, per_side: int, dead_zone: str) -> str | None:
    """One line for the start of a run when phi_eps_max exceeds WARN_FRACTION of phi's range, else None."""
    if not spread > 0 or phi_eps_max <= WARN_FRACTION * spread:
        return None
    head = (
        f"warning: phi_eps_max = {phi_eps_max:.3g} is {phi_eps_max / spread:.0%} of phi's range "
        f"({spread:.3g}): the {per_side} x {per_side} basis cannot represent this field"
    )
    if dead_zone in ("verbatim", "safe"):
        return (
            f"{head}, and the {dead_zone} dead zone ignores every error it can explain by that much, so the "
            f"estimate may stay near a_min; try -s estimator.dead_zone=l2 (or off), or a basis fitted with "
            f"rac basis / -s basis.per_side=auto"
        )
    return f"{head}; dead_zone = {dead_zone} does not depend on phi_eps_max, but rac basis shows what a finer one buys"
