"""Experiments over many runs: the paper's comparison, sweeps and the fault study, benchmarks, and a
lockstep run read like a recorded one.

The names below are imported when first used, so that a command needing one module of this package (say
``rac bench``) does not import them all: rejecting a bad option of ``rac bench large-log`` took 1.7 s of
imports before."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "claims": "world.experiments.compare",
    "run_comparison": "world.experiments.compare",
    "lockstep_run": "world.experiments.runs",
    "lockstep_to_mcap": "world.experiments.runs",
    "run_sweep": "world.experiments.sweeps",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
