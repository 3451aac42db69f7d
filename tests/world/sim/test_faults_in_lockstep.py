"""The scenario's faults in a whole lockstep run, and the partitions the world resolves from the start graph."""

from __future__ import annotations

import numpy as np
from conftest import small_scenario
from hypothesis import given
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from protocol.faults import FaultModel
from protocol.scenario import PartitionConfig
from world.experiments.runs import lockstep_run
from world.sim.resolve import articulation_points, partition_members, resolve_scenario
from world.sim.truth import compute_truth


def test_partition_members_come_from_the_start_graph():
    path_graph = [(1,), (0, 2), (1, 3), (2,)]
    pts = np.array([[0.1, 0.5], [0.3, 0.5], [0.6, 0.5], [0.9, 0.5]])
    assert articulation_points(path_graph) == [1, 2]
    assert partition_members(PartitionConfig(kind="cut-vertex"), pts, path_graph) == (1,)
    assert partition_members(PartitionConfig(kind="bisection"), pts, path_graph) == (0, 1)
    assert partition_members(PartitionConfig(kind="isolate", robot=3), pts, path_graph) == (3,)
    triangle = [(1, 2), (0, 2), (0, 1)]
    assert articulation_points(triangle) == []


@st.composite
def graphs(draw) -> list[tuple[int, ...]]:
    """Adjacency lists, not necessarily symmetric (an edge listed on one side only is still an edge)."""
    n = draw(st.integers(0, 12))
    edges = draw(st.sets(st.tuples(st.integers(0, max(0, n - 1)), st.integers(0, max(0, n - 1))), max_size=30))
    return [tuple(sorted({w for v, w in edges if v == u})) for u in range(n)] if n else []


def _scipy_components(adj: list[tuple[int, ...]], keep: list[int]) -> int:
    rows = [v for v in range(len(adj)) for _ in adj[v]]
    cols = [w for v in range(len(adj)) for w in adj[v]]
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(adj),) * 2)
    return connected_components(graph[keep][:, keep], directed=False)[0]


@given(graphs())
def test_cut_vertices_are_those_whose_removal_splits_the_graph_by_scipy(adj):
    n = len(adj)
    if n < 3:
        assert articulation_points(adj) == []
        return
    base = _scipy_components(adj, list(range(n)))
    expected = [v for v in range(n) if _scipy_components(adj, [u for u in range(n) if u != v]) > base]
    assert articulation_points(adj) == expected


def test_a_lockstep_run_with_faults_is_deterministic_and_logs_every_decision():
    s = small_scenario(
        "faults.loss=gilbert",
        "faults.loss_rate=0.3",
        "faults.burst_length=3",
        "faults.delay=uniform",
        "faults.delay_mean=0.02",
        "faults.delay_jitter=0.01",
        "faults.scope=robots",
        "clocks.offset_max=0.02",
        "run.duration=15",
    )
    truth = compute_truth(s)
    (a, run_a), (b, run_b) = lockstep_run(s, truth), lockstep_run(s, truth)
    assert np.array_equal(run_a.fault_table.reason, run_b.fault_table.reason) and np.array_equal(
        a.trajectory, b.trajectory
    )
    assert set(run_a.fault_table.kind) == {"flood", "state"}
    lost = np.mean(run_a.fault_table.reason == "burst-loss")
    assert 0.2 < lost < 0.4
    model = FaultModel(s.faults, s.run.seed)  # the log says what the model decides, message by message
    f = run_a.fault_table
    for k in range(len(f)):
        d = model.decide(str(f.kind[k]), int(f.sender[k]), int(f.receiver[k]), int(f.seq[k]), float(f.t[k]))
        assert (d.reason, len(d.delays)) == (f.reason[k], f.copies[k])


def test_a_partition_is_resolved_from_the_start_graph_and_cuts_its_members_off():
    s = small_scenario("faults.partitions=[{kind='bisection',start=1.0,end=3.0}]", "run.duration=10")
    truth = compute_truth(s)
    resolved = resolve_scenario(s, truth)
    members = resolved.faults.partitions[0].members
    assert len(members) == 2  # half of the four robots, by x
    _, run = lockstep_run(s, truth)
    f = run.fault_table
    cut = f.reason == "partition"
    assert cut.any() and (f.t[cut] >= 1.0).all() and (f.t[cut] < 3.0).all()
    crosses = np.isin(f.sender[cut], members) != np.isin(f.receiver[cut], members)
    assert crosses.all()  # only messages between the two sides are cut
