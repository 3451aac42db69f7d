"""The exploration tour: an open TSP path from where the robot stands through its basis centres.

Solved with Google OR-Tools' routing solver (first solution by cheapest arc, then greedy local
descent to a local optimum). It is deterministic for a given input, which the lockstep runner's
bit-identical replay needs, and needs no time limit at the ~25 points a robot owns.

The arc costs go to the solver as a matrix, not a Python callback: a callback runs Python inside the
solve, where a signal's KeyboardInterrupt is swallowed by the binding (the solve then goes on with zero
costs, a different tour, and Ctrl-C is lost). With the matrix the interrupt comes after the solve.
"""

from __future__ import annotations

import numpy as np

_SCALE = 1e6  # OR-Tools wants integer arc costs: distances in micro-units of length


def plan_tour(start: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Visit order (k,) of ``points`` (k, 2) for an open path beginning at ``start`` (2,)."""
    k = len(points)
    if k <= 2:
        if k == 2 and np.linalg.norm(points[1] - start) < np.linalg.norm(points[0] - start):
            return np.array([1, 0])
        return np.arange(k)
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    nodes = np.vstack([start[None, :], points])
    dist = np.rint(_SCALE * np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)).astype(np.int64)
    end = k + 1  # a free end depot: arriving there costs nothing, so the path is open
    cost = np.zeros((k + 2, k + 2), dtype=np.int64)
    cost[: k + 1, : k + 1] = dist
    manager = pywrapcp.RoutingIndexManager(k + 2, 1, [0], [end])
    routing = pywrapcp.RoutingModel(manager)
    routing.SetArcCostEvaluatorOfAllVehicles(routing.RegisterTransitMatrix(cost.tolist()))
    search = pywrapcp.DefaultRoutingSearchParameters()
    search.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    search.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GREEDY_DESCENT
    solution = routing.SolveWithParameters(search)
    if solution is None:  # cannot happen for a complete graph; keep a valid tour regardless
        return np.arange(k)
    order = []
    index = routing.Start(0)
    while not routing.IsEnd(index):
        node = manager.IndexToNode(index)
        if node != 0:
            order.append(node - 1)
        index = solution.Value(routing.NextVar(index))
    return np.array(order, dtype=int)


def path_length(start: np.ndarray, points: np.ndarray) -> float:
    """Length of the open polyline start -> points[0] -> points[1] -> ..."""
    if len(points) == 0:
        return 0.0
    nodes = np.vstack([start[None, :], points])
    return float(np.hypot(*np.diff(nodes, axis=0).T).sum())
