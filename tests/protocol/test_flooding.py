"""Algorithm 2: max-merge flooding in TDMA slots."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.flooding import (
    Mode,
    broadcast_due,
    current_slot,
    initial_flood,
    mark_broadcast,
    merge,
    next_broadcast_time,
    set_own_mode,
)


def test_merge_is_elementwise_max_and_modes_only_move_forward():
    s = initial_flood(0, 3, 0.5)
    s = merge(s, (1, 0, 2))
    assert s.modes == (1, 0, 2)
    assert merge(s, (0, 0, 0)).modes == (1, 0, 2)
    assert set_own_mode(s, Mode.PARTITION).modes == (1, 0, 2)
    assert set_own_mode(s, Mode.COVER).modes == (2, 0, 2)


@given(
    n=st.integers(1, 80),
    robot_frac=st.floats(0, 0.999),
    period=st.sampled_from([0.05, 0.3, 0.4, 0.5, 1 / 3, 2.0]),
    offset=st.sampled_from([0.0, 0.25, 0.5, 0.9]),
    last=st.integers(-1, 40),
    now=st.floats(0, 30),
)
def test_next_broadcast_time_is_due_and_never_in_the_past(n, robot_frac, period, offset, last, now):
    s = replace(initial_flood(int(robot_frac * n), n, period, offset=offset), last_period=last)
    t = next_broadcast_time(s, now)
    assert t >= now
    assert broadcast_due(s, t)
    assert current_slot(s, t) == s.robot


def test_one_broadcast_per_period_in_own_slot_from_its_offset_on():
    s = initial_flood(2, 5, 0.5, offset=0.4)  # slots of 0.1 s: robot 2 owns [0.2, 0.3), sends from 0.24
    times = []
    for k in range(1000):
        now = k * 0.001 * 3
        if broadcast_due(s, now):
            times.append(now)
            s = mark_broadcast(s, now)
    assert len(times) == 6  # periods 0..5 within 3 s
    for t in times:
        assert 0.24 - 1e-9 <= t % 0.5 < 0.3


def flood_until_all_explore(adj: list[set[int]], switch_times: np.ndarray, period: float) -> np.ndarray:
    """Event-driven Algorithm 2 on a fixed graph with perfect clocks: when each robot first holds all-explore."""
    n = len(adj)
    states = [initial_flood(i, n, period) for i in range(n)]
    done = np.full(n, np.inf)
    slot = period / n
    t = 0.0
    step = 0
    while np.isinf(done).any() and t < 100 * n * period:
        t = (step + states[0].offset) * slot  # each robot's broadcast point, mid-slot
        i = step % n
        step += 1
        for j in range(n):  # robots whose switch time has passed raise their own entry
            if switch_times[j] <= t:
                states[j] = set_own_mode(states[j], Mode.EXPLORE)
        if broadcast_due(states[i], t):
            states[i] = mark_broadcast(states[i], t)
            for j in adj[i]:
                states[j] = merge(states[j], states[i].modes)
        for j in range(n):
            if np.isinf(done[j]) and states[j].all_at_least(Mode.EXPLORE):
                done[j] = t
    return done


def graph_diameter(adj: list[set[int]]) -> int:
    n = len(adj)
    best = 0
    for s in range(n):
        dist = {s: 0}
        frontier = [s]
        while frontier:
            nxt = []
            for u in frontier:
                for v in adj[u]:
                    if v not in dist:
                        dist[v] = dist[u] + 1
                        nxt.append(v)
            frontier = nxt
        assert len(dist) == n, "graph must be connected"
        best = max(best, max(dist.values()))
    return best


@given(n=st.integers(2, 25), seed=st.integers(0, 10_000))
def test_all_explore_is_reached_within_the_diameter_bound(n, seed):
    """After the last robot switches, every robot holds all-explore within D periods (D = diameter <= n-1)."""
    from agents.geometry import make_region
    from world.sim.topology import voronoi_graph

    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 1, (n, 2))
    neighbours, _ = voronoi_graph(make_region([(0, 0), (1, 0), (1, 1), (0, 1)]), pts)
    adj = [set(nb) for nb in neighbours]
    period = 0.5
    switch = rng.uniform(0, 3, n)
    done = flood_until_all_explore(adj, switch, period)
    d = graph_diameter(adj)
    latest = switch.max()
    assert np.all(done >= latest - 1e-9)
    assert np.all(done - latest <= (d + 1) * period + 1e-9)
    assert np.all(done - latest <= n * period + 1e-9)  # the n T that Algorithm 1 waits


def test_flood_against_the_slot_order_takes_a_period_per_hop():
    """A path 0-1-...-5 whose last robot switches last: each hop waits for the next robot's slot, which in
    this numbering comes one period later, so robot 0 learns at 4 + 1/6 periods (diameter 5), plus half a
    slot: robots broadcast mid-slot."""
    n = 6
    adj = [{j for j in (i - 1, i + 1) if 0 <= j < n} for i in range(n)]
    switch = np.zeros(n)
    switch[n - 1] = 0.01
    done = flood_until_all_explore(adj, switch, 1.0)
    half = 0.5 / 6
    assert done[0] == pytest.approx(4 + 1 / 6 + half)
    assert done[n - 1] == pytest.approx(4 / 6 + half)  # the others' entries reach it with robot 4's first broadcast
    assert done.max() - switch.max() <= graph_diameter(adj) * 1.0
