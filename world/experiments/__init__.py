"""Experiments over many runs: the paper's comparison, sweeps and the fault study, benchmarks, and a
lockstep run read like a recorded one."""

from world.experiments.compare import claims, run_comparison
from world.experiments.runs import lockstep_run, lockstep_to_mcap
from world.experiments.sweeps import run_sweep

__all__ = ["claims", "lockstep_run", "lockstep_to_mcap", "run_comparison", "run_sweep"]
