"""Fewer points for a figure (``world.analysis.decimate``): short series whole, long ones thinned to the
budget with their ends, their spikes and their moving stretches kept."""

from __future__ import annotations

import numpy as np

from world.analysis.decimate import by_travel, envelope


def test_short_series_are_kept_whole():
    assert envelope(np.arange(10.0), most=10).tolist() == list(range(10))
    assert by_travel(np.zeros((10, 2, 2)), most=10).tolist() == list(range(10))


def test_the_envelope_keeps_the_ends_and_every_spike_within_budget():
    values = np.sin(np.linspace(0, 60, 100_000))
    values[[777, 31_337, 99_000]] = [5.0, -7.0, 9.0]
    values[5] = np.nan
    kept = envelope(values, most=400)
    assert kept[0] == 0 and kept[-1] == values.size - 1 and np.all(np.diff(kept) > 0)
    assert kept.size <= 402
    assert {777, 31_337, 99_000} <= set(kept.tolist())
    assert np.nanmax(values[kept]) == 9.0 and np.nanmin(values[kept]) == -7.0


def test_travel_thinning_keeps_motion_and_drops_standing_still():
    paths = np.zeros((50_000, 3, 2))
    paths[:1000, 1, 0] = np.linspace(0.0, 1.0, 1000)  # robot 1 drives for 1000 rows, then stands
    paths[1000:, 1, 0] = 1.0
    paths[:, 2] = np.nan  # a robot never seen
    kept = by_travel(paths, most=1000)
    assert kept[0] == 0 and kept[-1] == len(paths) - 1
    assert kept.size <= 1002
    assert np.max(np.diff(paths[kept, 1, 0])) <= 2.0 / 1000  # no jump longer than the budget's step
    assert np.count_nonzero(kept >= 1000) == 1  # standing still costs only the last row
    assert by_travel(np.ones((5000, 2, 2)), most=100).tolist() == [0, 4999]
