"""The scenario as the robots get it: what the world fills in before a run starts.

- ``basis.per_side = "auto"`` becomes the size ``compute_truth`` chose (``world.sim.basis_fit``);
- ``estimator.phi_eps_max = "auto"`` becomes the number (the robots know the bound);
- each partition's ``members`` (whom it cuts off) is taken from the start positions' Voronoi graph;
- the algorithm is found and its ``algorithm.params`` written out in full (``agents.plugins.checked``).
"""

from __future__ import annotations

import msgspec
import numpy as np

from agents.plugins import checked
from protocol.config import replace_in, scenario_from_dict, scenario_to_dict
from protocol.scenario import PartitionConfig, Scenario
from world.sim.basis_fit import basis_warning
from world.sim.model import initial_positions
from world.sim.topology import voronoi_graph
from world.sim.truth import Truth


def articulation_points(adj: list[tuple[int, ...]]) -> list[int]:
    """Cut vertices of an undirected graph, sorted: the vertices whose removal adds a connected component
    (the components counted again without each vertex; the graphs here have at most a few hundred)."""
    n = len(adj)
    if n < 3:
        return []
    both: list[set[int]] = [set() for _ in range(n)]
    for v in range(n):
        for w in adj[v]:
            if w != v:
                both[v].add(w)
                both[w].add(v)
    base = _components(both)
    return [v for v in range(n) if _components(both, without=v) > base]


def _components(adj: list[set[int]], without: int = -1) -> int:
    """How many connected components the graph has with the vertex ``without`` removed."""
    seen = [v == without for v in range(len(adj))]
    count = 0
    for start in range(len(adj)):
        if seen[start]:
            continue
        count += 1
        seen[start] = True
        stack = [start]
        while stack:
            for w in adj[stack.pop()]:
                if not seen[w]:
                    seen[w] = True
                    stack.append(w)
    return count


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
    s = checked(scenario)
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
