"""The compact columns a log is read into (``world.analysis.tables``), on the cases a clean run does not
have: observations out of tick order or twice, robots the run does not have, tuples of the wrong length."""

from __future__ import annotations

import numpy as np

from protocol.records import FaultBatch, FaultDecision, FloodMsg, Observation
from world.analysis.tables import FaultColumns, FloodColumns, ObservationColumns


def _obs(robot: int, tick: int, x: float) -> Observation:
    return Observation(
        robot=robot, seq=tick, stamp=0.05 * tick, tick=tick, position=(x, 0.5), samples=((x, 0.5, 1.0),), neighbours=()
    )


def test_trajectories_by_tick_with_the_later_of_two_observations_and_only_the_runs_robots():
    columns = ObservationColumns()
    for robot, tick, x in ((0, 5, 0.1), (1, 5, 0.2), (0, 6, 0.3), (0, 4, 0.4), (1, 6, 0.5), (0, 6, 0.6), (3, 6, 0.7)):
        columns.add(_obs(robot, tick, x))
    traj = columns.trajectories(2)
    assert traj.tick.tolist() == [4, 5, 6]
    np.testing.assert_allclose(traj.t, [0.2, 0.25, 0.3])
    np.testing.assert_equal(traj.positions[:, :, 0], [[0.4, np.nan], [0.1, 0.2], [0.6, 0.5]])
    assert columns.last_tick(0) == 6 and columns.last_tick(1) == 6 and columns.last_tick(2) == -1


def test_trajectories_in_order_are_the_same_as_out_of_order():
    ordered, shuffled = ObservationColumns(), ObservationColumns()
    rows = [(i, k, 0.01 * k + 0.1 * i) for k in range(50) for i in range(3)]
    for row in rows:
        ordered.add(_obs(*row))
    for j in np.random.default_rng(1).permutation(len(rows)):
        shuffled.add(_obs(*rows[j]))
    a, b = ordered.trajectories(3), shuffled.trajectories(3)
    assert np.array_equal(a.tick, b.tick) and np.array_equal(a.t, b.t) and np.array_equal(a.positions, b.positions)


def test_flood_tuples_are_padded_or_cut_to_the_team():
    floods = FloodColumns()
    for robot, modes in ((0, (1, 1)), (1, (2, 1, 0, 2)), (2, ())):
        floods.add(FloodMsg(robot=robot, seq=robot, stamp=0.1 * robot, modes=modes), 10 + robot)
    table = floods.table(3, lambda robot, stamp: stamp)
    assert table.modes.tolist() == [[1, 1, -1], [2, 1, 0], [-1, -1, -1]]
    assert table.log_time.tolist() == [10, 11, 12] and table.t.tolist() == [0.0, 0.1, 0.2]


def test_fault_kinds_and_reasons_come_back_as_names():
    faults = FaultColumns()
    assert faults.table().kind.tolist() == [] and len(faults.table()) == 0
    faults = FaultColumns()
    faults.add(
        FaultBatch(
            receiver=1,
            decisions=(
                FaultDecision(0.5, "flood", 0, 1, 3, "loss", ()),
                FaultDecision(0.6, "state", 2, 1, 4, "deliver", (0.0, 0.1)),
            ),
        )
    )
    table = faults.table()
    assert table.kind.tolist() == ["flood", "state"] and table.reason.tolist() == ["loss", "deliver"]
    assert table.copies.tolist() == [0, 2] and table.lost.tolist() == [True, False]
