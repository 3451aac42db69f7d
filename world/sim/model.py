"""The world as a sans-IO model: integrator dynamics (eq 1), the sensor, the topology and ground truth.

It holds the true positions and the latest command of each robot. Each tick it integrates the held
commands, reads the sensor along each robot's segment, recomputes the Voronoi graph and hands out one
observation per live robot. Both the lockstep runner and the world process drive this same class.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agents.algorithm import Algorithm, RobotSetup
from agents.core import PHASE_MODE
from agents.geometry import Cell
from agents.guard import guard
from agents.plugins import algorithm_of, params_of
from protocol.config import replace_in
from protocol.records import ERROR_NAMES, CommandMsg, ErrorSet, Observation, StateReport, TruthMsg
from protocol.scenario import Scenario
from world.sim.bound import theorem_bound
from world.sim.topology import voronoi_cells, voronoi_neighbours
from world.sim.truth import Truth, coverage_costs, reconstruction_errors

_PENDING_POINTS_MAX = 4096  # path points held for the world's Lambda_j before they are added (K: 7 MB at m = 225)


COINCIDENT = 1e-9  # starts closer than this share of Q's width to another count as one point
SEPARATION = 1e-3  # ... and are spread on a circle of this share of Q's width around it


def separate_coincident(points: np.ndarray, region) -> np.ndarray:
    """(n, 2) starts with coincident ones (a depot start) spread out, deterministically: each group of
    starts within ``COINCIDENT`` of its first member is placed on a circle of radius ``SEPARATION`` (of Q's
    width) around that point, member k of g at angle 2 pi k / g, in robot order, and any that falls
    outside Q is pulled towards Q's centroid until it is inside. Distinct starts are left as they are:
    Voronoi cells, and so Algorithm 1, need distinct positions."""
    xmin, xmax, ymin, ymax = region.bounds
    width = max(xmax - xmin, ymax - ymin)
    out = np.array(points, dtype=float)
    group = np.full(len(out), -1)
    for i in range(len(out)):
        if group[i] < 0:
            near = np.flatnonzero((np.hypot(*(out - out[i]).T) <= COINCIDENT * width) & (group < 0))
            group[near] = i
    centroid = region.vertices.mean(axis=0)
    for first in np.unique(group):
        members = np.flatnonzero(group == first)
        if len(members) < 2:
            continue
        centre = out[first].copy()
        for k, i in enumerate(members):
            angle = 2 * math.pi * k / len(members)
            p = centre + SEPARATION * width * np.array([math.cos(angle), math.sin(angle)])
            for _ in range(60):
                if region.contains(p[None, :], tol=0.0)[0]:
                    break
                p = centroid + 0.5 * (p - centroid) if np.allclose(p, centre) else centre + 0.5 * (p - centre)
            out[i] = p if region.contains(p[None, :], tol=0.0)[0] else centre + (centroid - centre) * (k / len(members))
    return out


def initial_positions(scenario: Scenario, truth: Truth) -> np.ndarray:
    """Start positions (n, 2): the configured list (coincident ones spread, ``separate_coincident``), or
    uniform in Q from the run's seed."""
    region = truth.geometry.region
    if scenario.robots.initial == "positions":
        return separate_coincident(np.array(scenario.robots.positions, dtype=float), region)
    rng = np.random.default_rng([scenario.run.seed, 1])
    xmin, xmax, ymin, ymax = region.bounds
    out: list[np.ndarray] = []
    while len(out) < scenario.robots.count:
        p = rng.uniform([xmin, ymin], [xmax, ymax])
        if region.contains(p[None, :], tol=0.0)[0]:
            out.append(p)
    return np.array(out)


def algorithm_reader(scenario: Scenario, truth: Truth, algorithm: Algorithm) -> Any:
    """What the world reads a robot's state messages with: the algorithm's configuration of robot 0."""
    known = truth.phi_grid if algorithm.needs_truth else None
    if scenario.estimator.phi_eps_max == "auto":  # the robots are told the number (world.sim.resolve)
        scenario = replace_in(scenario, **{"estimator.phi_eps_max": truth.optimal.phi_eps_max})
    return algorithm.configure(
        RobotSetup(0, scenario, truth.geometry, known_field=known), params_of(scenario, algorithm)
    )


class WorldModel:
    def __init__(
        self,
        scenario: Scenario,
        truth: Truth,
        positions: np.ndarray | None = None,
        *,
        algorithm: Algorithm | None = None,
        reader: Any = None,
    ) -> None:
        """``algorithm`` (default: the scenario's) and ``reader`` (its ``algorithm_reader``) say how the world
        reads the robots' state messages."""
        self.scenario = scenario
        self.truth = truth
        self.algorithm = guard(algorithm or algorithm_of(scenario))
        self.algorithm.basis_size = truth.optimal.a.size
        self.reader = reader if reader is not None else algorithm_reader(scenario, truth, self.algorithm)
        self.has_bound = "bound-17" in self.algorithm.properties  # the world keeps each Lambda_j only then
        self.has_consensus = "consensus" in self.algorithm.properties
        self.region = truth.geometry.region
        self.basis = truth.geometry.basis
        n = scenario.robots.count
        self.n = n
        self.dt = scenario.run.dt
        self.positions = initial_positions(scenario, truth) if positions is None else np.array(positions, float)
        self.velocities = np.zeros((n, 2))
        self.command_time = np.full(n, -math.inf)
        self.alive = np.ones(n, dtype=bool)
        self.tick = 0
        self.samples = [self._read_sensor(np.array([self.positions[i]]), i) for i in range(n)]
        self.obs_seq = np.zeros(n, dtype=int)
        self.latest: dict[int, StateReport] = {}
        # the world's own copy of each Lambda_j, integrated as the robots do, for the bound (17)
        self._lambdas = np.repeat(scenario.estimator.lambda0 * np.eye(self.basis.m)[None], n, axis=0)
        self._pending_paths: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (ids, points, weights)
        self.last_state_seq = np.full(n, -1)
        self.rejoined = np.zeros(n, dtype=bool)
        self._update_topology()
        self.converged_since: float | None = None
        self.zeroed_commands = 0

    @property
    def t(self) -> float:
        return self.tick * self.dt

    @property
    def lambdas(self) -> np.ndarray:
        """The world's own copy of each Lambda_j (n, m, m), integrated the way the robots do (for bound 17).
        The paths of the ticks since the last read are added now, one product per robot: the truth is read
        every few ticks, and one product of many points costs about what one of a tick's few points does."""
        if self._pending_paths:
            ids = np.concatenate([p[0] for p in self._pending_paths])
            points = np.concatenate([p[1] for p in self._pending_paths])  # (rows, k + 1, 2)
            weights = np.concatenate([p[2] for p in self._pending_paths])  # (rows, k + 1)
            self._pending_paths.clear()
            K = self.basis.evaluate(points.reshape(-1, 2)).reshape(*weights.shape, self.basis.m)
            for i in np.unique(ids):
                rows = ids == i
                Ki = K[rows].reshape(-1, self.basis.m)
                self._lambdas[i] += Ki.T @ (Ki * weights[rows].reshape(-1, 1))
        return self._lambdas

    # -- inputs

    def on_command(self, msg: CommandMsg, *, now: float | None = None) -> None:
        """Hold this velocity from now on; ``now`` is the world time it arrived (default: this tick)."""
        if not self.alive[msg.robot]:
            return
        self.velocities[msg.robot] = msg.velocity
        self.command_time[msg.robot] = self.t if now is None else now

    def on_state(self, msg: StateReport) -> None:
        i = msg.robot
        if not self.alive[i]:
            return
        if self.rejoined[i]:  # its first state since it came back: a restart numbers from zero again
            self.rejoined[i] = False
            if msg.seq < self.last_state_seq[i]:
                self.lambdas[i] = self.scenario.estimator.lambda0 * np.eye(self.basis.m)  # after what is pending
        previous = self.latest.get(i)
        if previous is None or msg.seq > previous.seq:
            self.latest[i] = msg
            self.last_state_seq[i] = msg.seq

    def drop_robot(self, robot: int) -> None:
        """A robot's process died: it stops, leaves the topology, and the others carry on."""
        self.alive[robot] = False
        self.velocities[robot] = 0.0
        self.latest.pop(robot, None)
        self._update_topology()

    def revive_robot(self, robot: int) -> None:
        """A robot's process is back (restarted, or resumed after its lease ran out): it rejoins where it is."""
        self.alive[robot] = True
        self.rejoined[robot] = True
        self.velocities[robot] = 0.0
        self.command_time[robot] = -math.inf
        self.samples[robot] = self._read_sensor(np.array([self.positions[robot]]), robot)
        self._update_topology()

    # -- the tick

    def advance(self) -> None:
        """Integrate eq 1 over one tick with the held commands, then read sensors and the topology.
        Every live robot at once: per-tick cost is a few array operations, not a Python loop per robot."""
        timeout = self.scenario.network.command_timeout
        stale = (self.t - self.command_time) > timeout + 1e-9
        stale &= np.any(self.velocities != 0.0, axis=1)
        self.zeroed_commands += int(np.count_nonzero(stale & self.alive))
        self.velocities[stale] = 0.0
        old = self.positions.copy()
        new = np.where(self.alive[:, None], old + self.velocities * self.dt, old)
        outside = self.alive & ~self.region.contains(new, tol=0.0)
        for i in np.flatnonzero(outside):
            new[i] = self.region.clamp(new[i])
        ids = np.flatnonzero(self.alive)
        if len(ids):
            k = self.scenario.sensor.samples_per_tick
            fractions = np.arange(1, k + 1) / k
            segments = old[ids, None, :] + fractions[None, :, None] * (new[ids] - old[ids])[:, None, :]  # (r, k, 2)
            self._accumulate(ids, np.concatenate([old[ids, None, :], segments], axis=1))
            readings = self._read_sensors(segments, ids)
            for row, i in enumerate(ids):
                self.samples[i] = np.column_stack([segments[row], readings[row]])
        self.positions = new
        self.tick += 1
        self._update_topology()

    def _update_topology(self) -> None:
        self.neighbours, self._cells = voronoi_neighbours(self.region, self.positions, self.alive), None

    @property
    def cells(self) -> list[Cell]:
        """The true Voronoi cells (computed when asked: only the pictures use them)."""
        if self._cells is None:
            self._cells = voronoi_cells(self.region, self.positions, self.alive)
        return self._cells

    def _read_sensors(self, segments: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """phi, plus each robot's own noise stream, at (r, k, 2) points -> (r, k)."""
        r, k, _ = segments.shape
        values = self.truth.field(segments.reshape(r * k, 2)).reshape(r, k)
        noise = self.scenario.sensor.noise_std
        if noise > 0:
            for row, i in enumerate(ids):
                rng = np.random.default_rng([self.scenario.run.seed, 2, self.tick, int(i)])
                values[row] = values[row] + noise * rng.standard_normal(k)
        return values

    def _read_sensor(self, points: np.ndarray, robot: int) -> np.ndarray:
        return np.column_stack([points, self._read_sensors(points[None], np.array([robot]))[0]])

    def _accumulate(self, ids: np.ndarray, paths: np.ndarray) -> None:
        """This tick's paths (r, k + 1, 2) of the robots ``ids``, with their trapezoid weights, for ``lambdas``."""
        r, points, _ = paths.shape
        seg = np.hypot(paths[:, 1:, 0] - paths[:, :-1, 0], paths[:, 1:, 1] - paths[:, :-1, 1])  # (r, k)
        w = np.zeros((r, points))
        w[:, :-1] += seg / 2
        w[:, 1:] += seg / 2
        moving = np.any(w > 0, axis=1)
        if moving.any() and self.has_bound:
            self._pending_paths.append((ids[moving], paths[moving], w[moving]))
        if sum(p[2].size for p in self._pending_paths) >= _PENDING_POINTS_MAX:  # bounded, however seldom read
            _ = self.lambdas

    def observations(self) -> list[Observation]:
        out = []
        for i in np.flatnonzero(self.alive):
            out.append(
                Observation(
                    robot=int(i),
                    seq=int(self.obs_seq[i]),
                    stamp=self.t,
                    tick=self.tick,
                    position=self.positions[i].copy(),
                    samples=self.samples[i],
                    neighbours=self.neighbours[i],
                )
            )
            self.obs_seq[i] += 1
        return out

    # -- ground truth

    def converged(self) -> bool:
        """Every live robot in cover, near its estimated centroid, parameters in consensus, for ``hold``."""
        c = self.scenario.run.convergence
        ids = [i for i in np.flatnonzero(self.alive)]
        ok = len(ids) > 0 and all(i in self.latest for i in ids)
        if ok:
            states = [self.latest[i] for i in ids]
            ok = all(s.phase == "cover" for s in states)
            ok = ok and max(float(np.linalg.norm(s.position - s.centroid)) for s in states) < c.position_tol
            if self.has_consensus:
                ok = ok and _spread([self.algorithm.basis_parameters(s) for s in states]) < c.consensus_tol
        if not ok:
            self.converged_since = None
            return False
        if self.converged_since is None:
            self.converged_since = self.t
        return self.t - self.converged_since >= c.hold - 1e-9

    def sample(self, *, converged: bool = False, missed_ticks: int = 0, with_errors: bool = True) -> TruthMsg:
        """The ground truth now: true and modelled cost, Lyapunov function, each robot's errors, bound (17)
        (the figures that read parameters in the paper's basis only for an algorithm that has them)."""
        truth, n = self.truth, self.n
        ids = np.flatnonzero(self.alive)
        pos = self.positions[ids]
        cost, cost_model = (
            coverage_costs(pos, truth.points, truth.weights, truth.model_weights) if len(ids) else (math.nan, math.nan)
        )
        nan = np.full(n, math.nan)
        centroid_error, param_error = nan.copy(), nan.copy()
        modes = np.full(n, -1)
        errors = {k: nan.copy() for k in ERROR_NAMES}
        a_opt = truth.optimal.a
        states = {i: self.latest[i] for i in ids if i in self.latest}
        params = {i: self.algorithm.basis_parameters(s) for i, s in states.items()}
        g = truth.geometry.grid
        for i, s in states.items():
            centroid_error[i] = float(np.linalg.norm(s.position - s.centroid))
            if params[i] is not None:
                param_error[i] = float(np.linalg.norm(params[i] - a_opt))
            modes[i] = PHASE_MODE[s.phase]
            phi_hat = self.algorithm.estimate(self.reader, s, g.xs, g.ys) if with_errors else None
            if phi_hat is not None:
                for k, v in reconstruction_errors(truth, phi_hat).items():
                    errors[k][i] = v
        with_params = bool(states) and all(a is not None for a in params.values())
        gain = self.scenario.estimator.adaptation_gain
        lyapunov = math.nan
        if with_params and len(states) == len(ids) and len(ids):
            lyapunov = cost_model + 0.5 * sum(float(np.sum((a - a_opt) ** 2)) for a in params.values()) / gain
        min_eig = (
            float(np.linalg.eigvalsh(self.lambdas[ids].sum(axis=0))[0]) if len(ids) and self.has_bound else math.nan
        )
        bound = math.nan
        if states and self.has_bound:
            e = self.scenario.estimator
            arr = lambda name: np.array([getattr(s, name) for s in states.values()])  # noqa: E731
            bound = theorem_bound(
                arr("lam_max"),
                arr("lam_min"),
                arr("beta_norm"),
                min_eig,
                phi_eps_max=self.phi_eps_max,
                lambda0=e.lambda0,
                a_max=e.a_max,
            )
        return TruthMsg.of(
            t=self.t,
            tick=self.tick,
            positions=self.positions.copy(),
            cost=cost,
            cost_model=cost_model,
            lyapunov=lyapunov,
            centroid_error=centroid_error,
            consensus=_spread(list(params.values())) if with_params else math.nan,
            param_error=param_error,
            bound=bound,
            min_eig_sum=min_eig,
            errors=ErrorSet(**errors),
            modes=modes,
            alive=self.alive.copy(),
            converged=converged,
            missed_ticks=missed_ticks,
        )

    @property
    def phi_eps_max(self) -> float:
        configured = self.scenario.estimator.phi_eps_max
        return self.truth.optimal.phi_eps_max if configured == "auto" else float(configured)


def _spread(vectors: list[np.ndarray]) -> float:
    """max_ij |a_i - a_j| (NaN if any entry is not finite: an unknown spread never counts as small)."""
    if len(vectors) < 2:
        return 0.0
    a = np.array(vectors)
    if not np.isfinite(a).all():
        return math.nan
    sq = (a**2).sum(axis=1)
    d2 = sq[:, None] + sq[None, :] - 2 * a @ a.T
    worst = float(d2.max())
    return math.sqrt(worst) if worst > 0.0 else 0.0
