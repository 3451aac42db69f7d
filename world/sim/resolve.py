"""The scenario as the robots get it: what the world fills in before a run starts.

- ``basis.per_side = "auto"`` becomes the size ``compute_truth`` chose (``world.sim.basis_fit``);
- ``estimator.phi_eps_max = "auto"`` becomes the number (the robots know the bound);
- each partition's ``members`` (whom it cuts off) is taken from the start positions' Voronoi graph.
"""

from __future__ import annotations

import msgspec
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from protocol.config import replace_in, scenario_from_dict, scenario_to_dict
from protocol.scenario import PartitionConfig, Scenario
from world.sim.basis_fit import basis_warning
from world.sim.model import initial_positions
from world.sim.topology import voronoi_graph
from world.sim.truth import Truth


def articulation_points(adj: list[tuple[int, ...]]) -> list[int]:
    """Cut vertices of an undirected graph, sorted: the vertices whose removal adds a connected component
    (scipy's components, once per vertex; the graphs here have at most a few hundred vertices)."""
    n = len(adj)
    if n < 3:
        return []
    rows = [v for v in range(n) for _ in adj[v]]
    cols = [w for v in range(n) for w in adj[v]]
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    base, _ = connected_components(graph, directed=False)
    cut = []
    for v in range(n):
        keep = np.flatnonzero(np.arange(n) != v)
        parts, _ = connected_components(graph[keep][:, keep], directed=False)
        if parts > base:
            cut.append(v)
    return cut


def partition_members(part: PartitionConfig, positions: np.ndarray, adj: list[tuple[int, ...]]) -> tuple[int, ...]:
    if part.members:
        return part.members
    if part.kind == "isolate":
        return (part.robot,)
    if part.kind == "bisection":
        order = np.argsort(positions[:, 0], kind="stable")
        return tuple(sorted(int(i) for i in order[: len(order) // 2]))
    cuts = articulation_points(adj)
    if cuts:
        return (cuts[0],)
    # a Voronoi graph is usually 2-connected: isolate the best-connected robot instead
    degrees = [len(a) for a in adj]
    return (int(np.argmax(degrees)),)


def resolve_scenario(scenario: Scenario, truth: Truth) -> Scenario:
    s = scenario
    if s.basis.per_side == "auto":
        s = replace_in(s, **{"basis.per_side": truth.geometry.basis.nx})
    if s.estimator.phi_eps_max == "auto":
        s = replace_in(s, **{"estimator.phi_eps_max": truth.optimal.phi_eps_max})
    if s.faults.partitions and any(not p.members for p in s.faults.partitions):
        positions = initial_positions(s, truth)
        adj, _ = voronoi_graph(truth.geometry.region, positions)
        parts = [msgspec.structs.replace(p, members=partition_members(p, positions, adj)) for p in s.faults.partitions]
        table = scenario_to_dict(s)
        table["faults"]["partitions"] = [scenario_to_dict(p) for p in parts]
        s = scenario_from_dict(table)
    return s


def start_warning(scenario: Scenario, truth: Truth) -> str | None:
    """The one line a run prints at its start when the basis fits phi poorly (phi_eps_max over 10% of phi's
    range), saying what that does to the dead zone and what to try; None when it fits."""
    resolved = resolve_scenario(scenario, truth)
    inside = truth.phi_grid[truth.inside]
    dead_zone = resolved.estimator.dead_zone if resolved.run.algorithm == "robust" else "off"
    return basis_warning(
        float(resolved.estimator.phi_eps_max),
        float(inside.max() - inside.min()),
        per_side=truth.geometry.basis.nx,
        dead_zone=dead_zone,
    )
