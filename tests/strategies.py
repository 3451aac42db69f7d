"""Hypothesis strategies and regions shared by the geometry and topology property tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from agents.geometry import make_region

UNIT = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])


def positions(n_min: int = 2, n_max: int = 30):
    """Distinct points of a 1/1000 lattice in the unit square: collinear and co-circular cases included."""
    point = st.tuples(st.integers(0, 1000), st.integers(0, 1000))
    return st.lists(point, min_size=n_min, max_size=n_max, unique=True).map(lambda p: np.array(p) / 1000.0)
