"""Experiments over many runs: the paper's comparison, sweeps and the fault study, benchmarks, and a
lockstep run read like a recorded one.

The names below are imported when first used, so that a command needing one module of this package (say
``rac bench``) does not import them all: rejecting a bad option of ``rac bench large-log`` took 1.7 s of
imports before."""

from __future__ import annotations

from protocol.lazy_exports import lazy_exports

_EXPORTS = {
    "claims": "world.experiments.compare",
    "run_comparison": "world.experiments.compare",
    "lockstep_run": "world.experiments.runs",
    "lockstep_to_mcap": "world.experiments.runs",
    "run_sweep": "world.experiments.sweeps",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
