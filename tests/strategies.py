"""Hypothesis strategies, regions and parameters shared by the property and unit tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from agents.geometry import make_region

UNIT = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])


def positions(n_min: int = 2, n_max: int = 30):
    """Distinct points of a 1/1000 lattice in the unit square: collinear and co-circular cases included."""
    point = st.tuples(st.integers(0, 1000), st.integers(0, 1000))
    return st.lists(point, min_size=n_min, max_size=n_max, unique=True).map(lambda p: np.array(p) / 1000.0)


def estimator_params(**changes):
    """The estimator's parameters the unit tests start from (m-independent), with ``changes``."""
    from agents import estimator as est

    base = dict(
        a_min=1e-3,
        a_max=1.0,
        lambda0=1e-6,
        gamma=5.0,
        zeta=5.0,
        gain=3.0,
        adaptation_gain=1.0,
        dead_zone="verbatim",
        phi_eps_max=0.05,
        courant=0.5,
        max_substeps=64,
    )
    base.update(changes)
    return est.EstimatorParams(**base)
