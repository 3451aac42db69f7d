"""The simulation: weighting functions, ground truth and theory, the communication graph, the world as a
sans-IO model, scenario resolution, and the in-process lockstep runner."""

from world.sim.fields import Field, build_field
from world.sim.lockstep import Lockstep, RunResult, run_lockstep, summary
from world.sim.model import WorldModel, initial_positions
from world.sim.resolve import resolve_scenario
from world.sim.topology import voronoi_graph
from world.sim.truth import Truth, compute_truth, run_context

__all__ = [
    "Field",
    "Lockstep",
    "RunResult",
    "Truth",
    "WorldModel",
    "build_field",
    "compute_truth",
    "initial_positions",
    "resolve_scenario",
    "run_context",
    "run_lockstep",
    "summary",
    "voronoi_graph",
]
