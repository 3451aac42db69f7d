"""The optional consensus weights of eq 9 normalised by the cell's shared perimeter
(``estimator.consensus_weights = "perimeter"``), against the paper's edge lengths l_ij."""

from __future__ import annotations

import numpy as np
import pytest
from strategies import estimator_params

from agents import core
from agents import estimator as est
from agents.basis import make_basis
from agents.geometry import CellMoments, make_region, voronoi_cell
from protocol.config import load_scenario
from protocol.records import Observation, RobotStateMsg

BASIS = make_basis((0, 1, 0, 1), 6, "auto")
M = BASIS.m
SQUARE = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])


def law(weights: str, **changes) -> est.EstimatorParams:
    """Consensus alone: no dead-zone term (gamma = 0) and no F term (no cell moments)."""
    return estimator_params(gamma=0.0, dead_zone="off", consensus_weights=weights, **changes)


NO_MOMENTS = CellMoments(mass=0.0, centroid=np.zeros(2), wx=np.zeros(M), wy=np.zeros(M))


def network(n: int, seed: int) -> tuple[np.ndarray, list[dict[int, float]]]:
    """Random positions in the unit square and each robot's shared edge lengths {j: l_ij}."""
    pts = np.random.default_rng(seed).uniform(0, 1, (n, 2))
    lengths = [voronoi_cell(SQUARE, pts[i], {j: pts[j] for j in range(n) if j != i}).edge_lengths() for i in range(n)]
    return pts, [{j: v for j, v in d.items() if v > 0} for d in lengths]


def consensus_run(
    a: np.ndarray, lengths: list[dict[int, float]], p: est.EstimatorParams, *, ticks: int, dt: float = 0.05
) -> np.ndarray:
    """Every robot adapts once per tick on its neighbours' parameters of the previous tick (lockstep)."""
    info = est.initial_information(M, 1e-6)
    for _ in range(ticks):
        a = np.array(
            [
                est.adapt(
                    a[i],
                    info,
                    NO_MOMENTS,
                    est.consensus_neighbours([(w, a[j]) for j, w in lengths[i].items()], M, p.consensus_weights),
                    p,
                    dt,
                )[0]
                for i in range(len(a))
            ]
        )
    return a


def spread(a: np.ndarray) -> float:
    return float(max(np.linalg.norm(a[i] - a[j]) for i in range(len(a)) for j in range(len(a))))


def test_perimeter_weights_sum_to_one_and_keep_the_ratios_of_the_edges():
    pairs = [(0.02, np.full(M, 0.1)), (0.06, np.full(M, 0.3)), (0.12, np.full(M, 0.9))]
    edge = est.consensus_neighbours(pairs, M, "edge")
    per = est.consensus_neighbours(pairs, M, "perimeter")
    assert edge.lengths.tolist() == [0.02, 0.06, 0.12]
    assert per.lengths.sum() == pytest.approx(1.0, rel=1e-15)
    assert per.lengths == pytest.approx(edge.lengths / 0.2, rel=1e-15)
    assert np.array_equal(per.params, edge.params)
    alone = est.consensus_neighbours([], M, "perimeter")  # no neighbour: no term, and no division by zero
    assert alone.lengths.size == 0 and est.consensus_term(np.full(M, 0.5), alone).tolist() == [0.0] * M


def test_edge_weights_keep_the_plain_mean_and_perimeter_weights_the_perimeter_weighted_mean():
    """The edge-length Laplacian is symmetric: sum_i a_i is invariant. Normalised rows are not: what stays
    is sum_i P_i a_i, with P_i = sum_j l_ij, so consensus lands on the perimeter-weighted mean."""
    _, lengths = network(12, seed=3)
    perimeter = np.array([sum(d.values()) for d in lengths])
    a0 = np.random.default_rng(1).uniform(0.2, 0.8, (12, M))
    a_edge = consensus_run(a0, lengths, law("edge"), ticks=1)
    a_per = consensus_run(a0, lengths, law("perimeter"), ticks=1)
    assert np.abs(a_edge.sum(axis=0) - a0.sum(axis=0)).max() < 1e-12
    assert np.abs(perimeter @ a_per - perimeter @ a0).max() < 1e-12
    assert np.abs(a_per.sum(axis=0) - a0.sum(axis=0)).max() > 1e-4  # not the plain mean


@pytest.mark.parametrize("n", [10, 40])
def test_perimeter_weights_reach_consensus_and_faster_on_small_cells(n):
    """Both reach agreement; with many small cells the l_ij are small and the normalised weights win."""
    _, lengths = network(n, seed=n)
    a0 = np.random.default_rng(n).uniform(0.2, 0.8, (n, M))
    edge = spread(consensus_run(a0, lengths, law("edge"), ticks=60))
    per = spread(consensus_run(a0, lengths, law("perimeter"), ticks=60))
    assert per < edge < spread(a0)
    if n == 40:
        assert per < edge / 2


def two_robot_params(weights: str, zeta: float) -> core.RobotParams:
    scenario = load_scenario(
        None,
        [
            "robots.count=2",
            "basis.per_side=4",
            "integration.resolution=20",
            "run.algorithm=standard",
            f"estimator.zeta={zeta}",
            f"estimator.consensus_weights={weights}",
        ],
    )
    return core.make_params(scenario, 0, 0.05)


def step_with_a_neighbour(p: core.RobotParams) -> np.ndarray:
    """Robot 0 at (0.1, 0.1) hears robot 1 at (0.9, 0.9): they share the diagonal, l_01 = sqrt(2)."""

    def obs(tick: int) -> Observation:
        return Observation(
            robot=0,
            seq=tick,
            stamp=tick * 0.05,
            tick=tick,
            position=np.array([0.1, 0.1]),
            samples=np.array([[0.1, 0.1, 0.5]]),
            neighbours=(1,),
        )

    state, _ = core.on_observation(p, core.initial_state(p), obs(0), now=0.0)
    state, verdict = core.on_message(
        p,
        state,
        RobotStateMsg(
            robot=1,
            seq=0,
            stamp=0.0,
            tick=0,
            position=np.array([0.9, 0.9]),
            a_hat=np.full(16, 0.6),
            mode=2,
            phase="cover",
            used=(),
            centroid=np.array([0.9, 0.9]),
            lam_max=1e-6,
            lam_min=1e-6,
            beta_norm=0.0,
            mass=0.0,
        ),
    )
    assert verdict == "used"
    state, _ = core.on_observation(p, state, obs(1), now=0.05)
    return state.a_hat


def test_the_core_divides_the_edge_by_the_perimeter_only_when_asked():
    """One neighbour: the normalised weight is 1 where the paper's is l_01 = sqrt(2), so the remedy's step
    is the paper's step with zeta / sqrt(2)."""
    assert two_robot_params("edge", 5.0).estimator.consensus_weights == "edge"
    per = step_with_a_neighbour(two_robot_params("perimeter", 5.0))
    edge = step_with_a_neighbour(two_robot_params("edge", 5.0))
    scaled = step_with_a_neighbour(two_robot_params("edge", 5.0 / np.sqrt(2)))
    assert np.abs(per - scaled).max() < 1e-12
    assert np.abs(per - edge).max() > 1e-3
