"""The world model's own Lambda_j (for bound 17): summed when read, equal to the sum of each tick's paths."""

from __future__ import annotations

import numpy as np
from conftest import small_scenario

from world.sim.model import WorldModel
from world.sim.truth import compute_truth


def by_hand(world: WorldModel, paths: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """lambda0 I plus, for each tick's (ids, paths (r, k + 1, 2)), the trapezoid-weighted K^T K of each path."""
    out = np.repeat(world.scenario.estimator.lambda0 * np.eye(world.basis.m)[None], world.n, axis=0)
    for ids, path in paths:
        for i, points in zip(ids, path):
            seg = np.hypot(*np.diff(points, axis=0).T)
            w = np.zeros(len(points))
            w[:-1] += seg / 2
            w[1:] += seg / 2
            K = world.basis.evaluate(points)
            out[i] += K.T @ (K * w[:, None])
    return out


def test_the_lambdas_read_at_any_time_are_the_sum_of_every_ticks_paths():
    scenario = small_scenario()
    world = WorldModel(scenario, compute_truth(scenario))
    rng = np.random.default_rng(5)
    given: list[tuple[np.ndarray, np.ndarray]] = []
    for tick in range(200):  # more points than are held before a sum: some are added unasked
        ids = np.sort(rng.choice(world.n, size=rng.integers(1, world.n + 1), replace=False))
        path = rng.random((len(ids), 4, 2))
        path[0, :] = path[0, 0]  # one robot stands still: it adds nothing
        world._accumulate(ids, path)
        given.append((ids, path))
        if tick in (0, 7, 150):
            assert np.allclose(world.lambdas, by_hand(world, given), rtol=1e-12, atol=1e-12)
    assert np.allclose(world.lambdas, by_hand(world, given), rtol=1e-12, atol=1e-12)
    assert not world._pending_paths
