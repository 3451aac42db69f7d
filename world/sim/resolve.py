"""The scenario as the robots get it: what the world fills in before a run starts.

- ``estimator.phi_eps_max = "auto"`` becomes the number (the robots know the bound);
- each partition's ``members`` (whom it cuts off) is taken from the start positions' Voronoi graph.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.config import replace_in, scenario_from_dict, scenario_to_dict
from protocol.scenario import PartitionConfig, Scenario
from world.sim.model import initial_positions
from world.sim.topology import voronoi_graph
from world.sim.truth import Truth


def articulation_points(adj: list[tuple[int, ...]]) -> list[int]:
    """Cut vertices of an undirected graph (Tarjan), sorted."""
    n = len(adj)
    order, low, parent = [-1] * n, [0] * n, [-1] * n
    cut: set[int] = set()
    counter = 0
    for root in range(n):
        if order[root] != -1:
            continue
        stack = [(root, iter(adj[root]))]
        order[root] = low[root] = counter
        counter += 1
        children = 0
        while stack:
            v, it = stack[-1]
            w = next(it, None)
            if w is None:
                stack.pop()
                if stack:
                    u = stack[-1][0]
                    low[u] = min(low[u], low[v])
                    if parent[u] != -1 and low[v] >= order[u]:
                        cut.add(u)
                continue
            if order[w] == -1:
                parent[w] = v
                if v == root:
                    children += 1
                order[w] = low[w] = counter
                counter += 1
                stack.append((w, iter(adj[w])))
            elif w != parent[v]:
                low[v] = min(low[v], order[w])
        if children > 1:
            cut.add(root)
    return sorted(cut)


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
    if s.estimator.phi_eps_max == "auto":
        s = replace_in(s, **{"estimator.phi_eps_max": truth.optimal.phi_eps_max})
    if s.faults.partitions and any(not p.members for p in s.faults.partitions):
        positions = initial_positions(s, truth)
        adj, _ = voronoi_graph(truth.geometry.region, positions)
        parts = [dataclasses.replace(p, members=partition_members(p, positions, adj)) for p in s.faults.partitions]
        table = scenario_to_dict(s)
        table["faults"]["partitions"] = [scenario_to_dict(p) for p in parts]
        s = scenario_from_dict(table)
    return s
