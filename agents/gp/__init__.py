"""The Gaussian-process coverage baseline, the first plugin (``algorithm.kind = "gp"``; docs/algorithms.md)."""

from agents.gp.algorithm import ALGORITHM, GaussianProcess, GPParams

__all__ = ["ALGORITHM", "GPParams", "GaussianProcess"]
