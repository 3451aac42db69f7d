"""Fewer points for a figure: a long run's series hold more points than a picture has pixels, and drawing
them all costs time and memory for nothing. Pure functions over numpy arrays; each returns the indices
to keep, in order, first and last included."""

from __future__ import annotations

import numpy as np

MAX_POINTS = 4000  # per series, in a figure a thousand pixels wide


def by_travel(paths: np.ndarray, most: int = MAX_POINTS) -> np.ndarray:
    """Rows of ``paths`` (T, n, 2) to keep so that between two kept rows no robot moves more than about
    1 / most of the longest path: fast stretches keep their detail, standing still costs no points."""
    count = len(paths)
    if count <= most:
        return np.arange(count)
    step = np.linalg.norm(np.diff(paths, axis=0), axis=2)
    step = np.where(np.isfinite(step), step, 0.0).max(axis=1)
    travel = np.concatenate([[0.0], np.cumsum(step)])
    if travel[-1] <= 0:
        return np.array([0, count - 1])
    marks = np.searchsorted(travel, np.linspace(0.0, travel[-1], most), side="left")
    return np.unique(np.concatenate([[0], np.minimum(marks, count - 1), [count - 1]]))


def envelope(values: np.ndarray, most: int = MAX_POINTS) -> np.ndarray:
    """Indices of ``values`` (k,) to keep: in each of ``most / 2`` equal stretches, its lowest and its
    highest value, so spikes stay in the picture."""
    count = len(values)
    if count <= most:
        return np.arange(count)
    starts = np.linspace(0, count, most // 2, endpoint=False).astype(int)
    finite = np.where(np.isfinite(values), values, np.nan)
    low = np.where(np.isnan(finite), np.inf, finite)
    high = np.where(np.isnan(finite), -np.inf, finite)
    keep = [[0, count - 1]]
    for reduce, filled in ((np.minimum, low), (np.maximum, high)):
        extreme = reduce.reduceat(filled, starts)
        stretch = np.repeat(np.arange(starts.size), np.diff(np.append(starts, count)))
        hits = np.flatnonzero(filled == extreme[stretch])
        first = np.unique(stretch[hits], return_index=True)[1]
        keep.append(hits[first])
    return np.unique(np.concatenate(keep))
