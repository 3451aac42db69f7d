"""The recorder's stop: how long it keeps recording after the run's stop message."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from world.nodes.recorder import REPORT_WAIT_MAX_S, stop_deadline

GRACE = 0.5


@given(
    st.floats(0, 1e6),
    st.floats(0, 100),
    st.floats(0.01, 5),
    st.integers(1, 1000),
)
def test_the_wait_after_the_stop_is_at_least_the_grace_and_at_most_its_cap(stopped, after, grace, robots):
    end = stop_deadline(stopped, stopped + after, grace, robots)
    assert stopped + grace <= end + 1e-9
    assert end <= stopped + max(grace, min(REPORT_WAIT_MAX_S, 0.05 * robots)) + 1e-9
    assert end <= stopped + after + grace + 1e-9  # quiet for the grace: done


def test_up_to_ten_robots_the_recorder_stops_a_grace_after_the_stop_whatever_arrives():
    for robots in (1, 4, 10):
        for after in (0.0, 0.3, 2.0):
            assert stop_deadline(100.0, 100.0 + after, GRACE, robots) == 100.0 + GRACE


def test_a_hundred_robots_reporting_for_seconds_are_waited_for_while_they_keep_coming():
    stopped, end = 100.0, 100.0 + GRACE
    for arrival in (100.3, 100.7, 101.1, 101.5, 101.9):  # reports every 0.3 to 0.4 s
        assert arrival < end  # each arrives before the recorder would have finished
        end = stop_deadline(stopped, arrival, GRACE, 100)
    assert end == 101.9 + GRACE  # quiet for the grace after the last
    assert stop_deadline(stopped, 110.0, GRACE, 100) == stopped + REPORT_WAIT_MAX_S  # never past the cap
