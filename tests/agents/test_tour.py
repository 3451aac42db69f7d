"""The exploration tour (an open TSP path through OR-Tools)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agents.tour import path_length, plan_tour


@pytest.mark.parametrize("k", [0, 1, 2, 3, 5, 7])
def test_small_tours_are_optimal_open_paths(k):
    rng = np.random.default_rng(k)
    pts, start = rng.uniform(0, 1, (k, 2)), rng.uniform(0, 1, 2)
    order = plan_tour(start, pts)
    assert sorted(order.tolist()) == list(range(k))
    best = min((path_length(start, pts[list(p)]) for p in itertools.permutations(range(k))), default=0.0)
    assert path_length(start, pts[order]) == pytest.approx(best, rel=1e-6)


def test_large_tours_visit_everything_once_deterministically_and_beat_nearest_neighbour():
    rng = np.random.default_rng(9)
    pts, start = rng.uniform(0, 1, (40, 2)), np.array([0.5, 0.5])
    order = plan_tour(start, pts)
    assert sorted(order.tolist()) == list(range(40))
    assert np.array_equal(order, plan_tour(start, pts))
    left, here, greedy = set(range(40)), start, []
    while left:
        nxt = min(left, key=lambda j: np.linalg.norm(pts[j] - here))
        greedy.append(nxt)
        left.remove(nxt)
        here = pts[nxt]
    assert path_length(start, pts[order]) <= path_length(start, pts[greedy]) + 1e-9


def test_an_interrupt_during_the_solve_is_raised_not_lost():
    """Ctrl-C in the middle of a solve raises KeyboardInterrupt (with a Python arc-cost callback, the
    binding swallowed it inside the solve and returned a different tour)."""
    import os
    import signal
    import threading

    pts = np.random.default_rng(3).uniform(0, 1, (300, 2))  # a solve of about a second
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            plan_tour(np.zeros(2), pts)
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
