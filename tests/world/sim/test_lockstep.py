"""The lockstep runner: determinism, Algorithm 1's guarantees, and the Lyapunov function in cover mode."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import small_scenario

from protocol.flooding import Mode
from protocol.records import ModeEvent
from world.experiments.runs import lockstep_run
from world.sim.lockstep import run_lockstep, summary
from world.sim.model import initial_positions
from world.sim.truth import compute_truth


def run(*overrides: str, **kwargs):
    scenario = small_scenario(*overrides)
    truth = compute_truth(scenario)
    return scenario, truth, run_lockstep(scenario, truth, **kwargs)


def run_with_log(*overrides: str):
    scenario = small_scenario(*overrides)
    truth = compute_truth(scenario)
    result, log = lockstep_run(scenario, truth)
    return scenario, truth, result, log


@pytest.fixture(scope="module")
def robust_runs():
    """Seeds 0-3 of the small scenario with their logs, run once for the tests of this module that read them."""
    return {seed: run_with_log(f"run.seed={seed}") for seed in range(4)}


def test_the_same_seed_gives_bit_identical_runs(robust_runs):
    a = robust_runs[3][2]
    _, _, b = run("run.seed=3")
    assert np.array_equal(a.trajectory, b.trajectory)
    assert [s.cost for s in a.samples] == [s.cost for s in b.samples]
    assert all(np.array_equal(x.a_hat, y.a_hat) for x, y in zip(a.final_states, b.final_states))
    assert np.array_equal(a.trajectory[0], initial_positions(robust_runs[3][0], robust_runs[3][1]))
    other = small_scenario("run.seed=4")  # and another seed starts elsewhere
    assert not np.array_equal(a.trajectory[0], initial_positions(other, compute_truth(other)))


@pytest.mark.parametrize("seed", range(4))
def test_robust_runs_tour_every_centre_converge_and_keep_modes_monotone(robust_runs, seed):
    scenario, truth, result, log = robust_runs[seed]
    assert result.converged
    toured = {c for ids in result.tours.values() for c in ids}
    assert toured == set(range(truth.geometry.basis.m))
    final = summary(result, truth)
    assert final["max_centroid_error"] < scenario.run.convergence.position_tol
    assert final["consensus"] < scenario.run.convergence.consensus_tol
    last_mode: dict[int, int] = {}
    for record in log.event_records:
        if isinstance(record.event, ModeEvent):
            mode = int(Mode[record.event.mode.upper()])
            assert mode > last_mode.get(record.event.robot, Mode.PARTITION)
            last_mode[record.event.robot] = mode
    assert set(last_mode.values()) == {Mode.COVER}


def test_every_robot_is_stopped_when_any_robot_plans_its_tour(robust_runs):
    """By true positions: between the tick a tour is planned and the next, no other robot moves."""
    from world.analysis.checkers import check_stopped_at_tour

    for seed in (1, 2):
        _, _, _, log = robust_runs[seed]
        verdict = check_stopped_at_tour(log)
        assert verdict.status == "true" and verdict.stats["checked"] == 4, verdict.detail


@pytest.mark.parametrize("seed", range(4))
def test_the_lyapunov_function_does_not_increase_in_cover_mode(seed):
    """eq 18 with H under K^T a, sampled every tick once all robots cover.

    Measured: the largest step increase over seeds 0-3 is 2.4e-6 of V (seed 3 at dt = 0.05, an Euler
    step of the positions); at dt = 0.025 none increases by more than 1e-12 of V.
    """
    scenario, _, result = run(f"run.seed={seed}", "run.stop_on_convergence=false", sample_interval=0.05)
    v = np.array([s.lyapunov for s in result.samples])
    cover = np.array([(s.modes[s.alive] == Mode.COVER).all() for s in result.samples])
    both = np.flatnonzero(cover[:-1] & cover[1:])
    assert len(both) > 100
    increase = np.diff(v)[both]
    assert increase.max() <= 1e-5 * v[both[0]]
    assert v[both[-1] + 1] < v[both[0]]


def test_baselines_skip_exploration():
    _, _, standard = run("run.algorithm=standard")
    _, _, clairvoyant = run("run.algorithm=clairvoyant")
    for result in (standard, clairvoyant):
        assert result.tours == {}
        assert all(s.phase == "cover" for s in result.final_states)
    assert np.all(clairvoyant.final_states[0].a_hat == 1e-3)  # it never learns
