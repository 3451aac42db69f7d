"""Experiments over many runs: the paper's comparison, sweeps and the fault study, benchmarks, and a
lockstep run read like a recorded one."""
